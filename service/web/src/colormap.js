// Colour maps of depth, confidence and error maps: the ramp of the service's PNG previews
// (mvs/previews.py), applied to the 16-bit PNG maps with their value range (X-Value-Min / X-Value-Max).
import { objectUrl } from "./api.js";
import { el } from "./ui.js";

const RAMP = [
  [48, 18, 59], [65, 69, 171], [70, 117, 237], [57, 162, 252], [27, 207, 212], [36, 236, 166],
  [97, 252, 108], [164, 252, 60], [209, 232, 52], [243, 198, 58], [254, 155, 45], [243, 99, 21],
  [217, 56, 6], [177, 25, 1], [122, 4, 3],
];

export function rampColour(t) {
  const x = Math.max(0, Math.min(1, t)) * (RAMP.length - 1);
  const i = Math.min(Math.floor(x), RAMP.length - 2);
  const w = x - i;
  return RAMP[i].map((c, k) => Math.round(c * (1 - w) + RAMP[i + 1][k] * w));
}

function ticks(lo, hi, n = 5) {
  return Array.from({ length: n }, (_, i) => lo + ((hi - lo) * i) / (n - 1));
}

function colourBar(lo, hi, unit, digits) {
  const canvas = el("canvas.scale-ramp", { width: 256, height: 12 });
  const ctx = canvas.getContext("2d");
  for (let x = 0; x < 256; x++) {
    const [r, g, b] = rampColour(x / 255);
    ctx.fillStyle = `rgb(${r},${g},${b})`;
    ctx.fillRect(x, 0, 1, 12);
  }
  const labels = el("div.scale-ticks", {}, ticks(lo, hi).map((v) => el("span", { text: v.toFixed(digits) })));
  return el("div.scale", {}, canvas, labels, el("div.scale-unit", { text: unit }));
}

/** A figure with the map coloured by value and its colour scale. kind: depth | confidence | error. */
export async function mapFigure(path, kind, caption) {
  const { url, response } = await objectUrl(path);
  const lo = Number(response.headers.get("X-Value-Min"));
  const hi = Number(response.headers.get("X-Value-Max"));
  const image = new Image();
  image.src = url;
  await image.decode();
  const canvas = el("canvas.map", { width: image.naturalWidth, height: image.naturalHeight, "data-kind": kind });
  const ctx = canvas.getContext("2d", { willReadFrequently: true });
  ctx.drawImage(image, 0, 0);
  const pixels = ctx.getImageData(0, 0, canvas.width, canvas.height);
  const d = pixels.data;
  let valid = 0;
  for (let i = 0; i < d.length; i += 4) {
    const p8 = d[i];
    if (p8 === 0) {
      d[i] = d[i + 1] = d[i + 2] = 0; // no value
      continue;
    }
    valid++;
    // The 16-bit value p16 ~ 257 * p8: value = lo + (p16 - 1) / 65534 * (hi - lo); colour by (value - lo) / (hi - lo).
    const t = (p8 * 257 - 1) / 65534;
    const [r, g, b] = rampColour(t);
    d[i] = r;
    d[i + 1] = g;
    d[i + 2] = b;
    d[i + 3] = 255;
  }
  ctx.putImageData(pixels, 0, 0);
  URL.revokeObjectURL(url);
  canvas.dataset.valid = String(valid);
  const unit = kind === "confidence" ? "probability" : kind === "error" ? "|depth − ground truth| (m)" : "depth (m)";
  const digits = kind === "confidence" ? 2 : hi - lo < 0.1 ? 4 : hi - lo < 10 ? 2 : 1;
  return el("figure.map-figure", { "data-kind": kind }, canvas, colourBar(lo, hi, unit, digits), el("figcaption", { text: caption }));
}
