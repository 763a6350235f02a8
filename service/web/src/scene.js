// A scene chosen in the browser (a dropped folder, an archive, picked files), checked here with the
// rules the server applies (service/uploads.py and mvs/scene.py) before any byte is sent: scene file
// names, safe paths, content matching the extension, the layout (images, cameras, pair file), the
// pair file's syntax and views, the views filter, and the upload limits of GET /options. A scene
// without cams/ and pair.txt is photos without cameras (service/jobs.py validate_photos): photos
// only, at least 3, no views filter; photos directly in the folder are sent as images/NAME, as the CLI does.
import { unzipSync } from "fflate";

export const SCENE_NAMES = [
  [/^images\/\d{8}\.(jpg|jpeg|png)$/i, "images/{id:08d}.jpg|jpeg|png"],
  [/^images\/[A-Za-z0-9][A-Za-z0-9._+-]{0,200}\.(jpg|jpeg|png)$/i, "images/NAME.jpg|jpeg|png (photos without cameras)"],
  [/^cams\/\d{8}_cam\.txt$/, "cams/{id:08d}_cam.txt"],
  [/^pair\.txt$/, "pair.txt"],
  [/^gt_depths\/\d{8}\.pfm$/, "gt_depths/{id:08d}.pfm"],
  [/^gt_points\.ply$/, "gt_points.ply"],
];
// Photos without cameras (mvs/sfm/photos.py PHOTO_NAME, MIN_PHOTOS): the worker runs structure from motion.
const PHOTO = /\.(jpg|jpeg|png)$/i;
const PHOTO_NAME = /^[A-Za-z0-9][A-Za-z0-9._+-]{0,200}\.(jpg|jpeg|png)$/i;
const MIN_PHOTOS = 3;
const JUNK = /(^|\/)(__MACOSX\/.*|\.DS_Store|Thumbs\.db|desktop\.ini|\._[^/]*)$/;
const MAGIC = [
  [/\.(jpg|jpeg)$/i, [[0xff, 0xd8, 0xff]], "a JPEG image"],
  [/\.png$/i, [[0x89, 0x50, 0x4e, 0x47, 0x0d, 0x0a, 0x1a, 0x0a]], "a PNG image"],
  [/\.pfm$/, [[0x50, 0x66], [0x50, 0x46]], "a PFM depth map"],
  [/\.ply$/, [[0x70, 0x6c, 0x79]], "a PLY point cloud"],
];
export const ARCHIVE = /\.(zip|tar|tar\.gz|tgz|tar\.bz2|tbz2|tar\.xz|txz)$/i;

/** A problem found here; the message names the file (and line) like the server's. */
export class SceneProblem extends Error {}

function safePath(path) {
  if (!path || path.length > 255) return `${path}: a file name must have 1 to 255 characters`;
  // eslint-disable-next-line no-control-regex
  if (/[\x00-\x1f\x7f]/.test(path)) return `${JSON.stringify(path)}: control characters are not allowed in file names`;
  if (path.includes("\\")) return `${path}: backslashes are not allowed in file names`;
  if (path.startsWith("/") || /^[A-Za-z]:/.test(path)) return `${path}: absolute paths are not allowed`;
  if (path.split("/").includes("..")) return `${path}: '..' is not allowed in file names`;
  return null;
}

/** Strip one top-level folder holding the whole scene, as the server and the CLI do. */
function commonRoot(paths) {
  const tops = new Set(paths.map((p) => (p.includes("/") ? p.split("/")[0] : null)));
  if (tops.size !== 1) return null;
  const [top] = tops;
  if (top === null || ["images", "cams", "gt_depths"].includes(top)) return null;
  return top + "/";
}

/** entries: [{path, blob}] with "/"-separated paths. Returns {files, leftOut} (files sorted by path). */
export function sceneFiles(entries) {
  const problems = [];
  const kept = entries.filter((e) => !JUNK.test(e.path) && !e.path.endsWith("/"));
  for (const e of kept) {
    const bad = safePath(e.path);
    if (bad) problems.push(bad);
  }
  if (problems.length) throw new SceneProblem(problems.join("\n"));
  const root = commonRoot(kept.map((e) => e.path));
  const paths = kept.map((e) => (root ? e.path.slice(root.length) : e.path));
  // Photos without cameras may lie directly in the folder (mvs/sfm/photos.py photo_folder): sent as
  // images/NAME, and images/ is then left out, as the CLI does.
  const photos = !paths.some((p) => p.startsWith("cams/") || p === "pair.txt");
  const ownPhotos = photos && paths.some((p) => !p.includes("/") && PHOTO.test(p));
  if (photos) {
    const folder = ownPhotos ? "" : "images/";
    const bad = paths.filter((p) => p.startsWith(folder) && !p.slice(folder.length).includes("/") && PHOTO.test(p) && !PHOTO_NAME.test(p.slice(folder.length)));
    if (bad.length) {
      throw new SceneProblem(
        `${ownPhotos ? "the folder" : "images"}: photo name(s) ${bad.slice(0, 10).join(", ")} are not accepted; use letters, digits and '._+-' only, ending in .jpg, .jpeg or .png`,
      );
    }
  }
  const files = [];
  const leftOut = [];
  const seen = new Set();
  for (const [i, e] of kept.entries()) {
    let path = paths[i];
    if (ownPhotos && path.startsWith("images/")) {
      leftOut.push(path);
      continue;
    }
    if (ownPhotos && !path.includes("/") && PHOTO.test(path)) path = "images/" + path;
    if (SCENE_NAMES.some(([re]) => re.test(path))) {
      if (seen.has(path)) throw new SceneProblem(`${path} appears twice`);
      seen.add(path);
      files.push({ path, size: e.blob.size, blob: e.blob });
    } else leftOut.push(path);
  }
  files.sort((a, b) => (a.path < b.path ? -1 : 1));
  return { files, leftOut };
}

async function head(blob, n) {
  return new Uint8Array(await blob.slice(0, n).arrayBuffer());
}

function parsePair(text) {
  const rows = text
    .split(/\r?\n/)
    .map((line, i) => [i + 1, line.trim().split(/\s+/)])
    .filter(([, t]) => t[0] !== "");
  const where = "pair.txt";
  if (!rows.length) throw new SceneProblem(`${where}: empty pair file`);
  const int = (tok, n, what) => {
    if (!/^[+-]?\d+$/.test(tok)) throw new SceneProblem(`${where}:${n}: ${what} must be an integer, got '${tok}'`);
    return Number(tok);
  };
  const [n0, first] = rows[0];
  if (first.length !== 1) throw new SceneProblem(`${where}:${n0}: expected the number of views alone on the first line`);
  const count = int(first[0], n0, "view count");
  if (rows.length !== 1 + 2 * count) {
    throw new SceneProblem(
      `${where}: header (line ${n0}) says ${count} views, so ${1 + 2 * count} non-empty lines are expected, got ${rows.length}`,
    );
  }
  const pairs = new Map();
  for (let v = 0; v < count; v++) {
    const [nRef, refTokens] = rows[1 + 2 * v];
    const [nSrc, srcTokens] = rows[2 + 2 * v];
    if (refTokens.length !== 1) throw new SceneProblem(`${where}:${nRef}: expected a single reference id`);
    const ref = int(refTokens[0], nRef, "reference id");
    if (pairs.has(ref)) throw new SceneProblem(`${where}:${nRef}: reference id ${ref} appears twice`);
    const k = int(srcTokens[0], nSrc, "source count");
    if (k < 0 || srcTokens.length !== 1 + 2 * k) {
      throw new SceneProblem(`${where}:${nSrc}: says ${k} source views, so ${1 + 2 * k} values are expected, got ${srcTokens.length}`);
    }
    const sources = [];
    for (let j = 0; j < k; j++) {
      const src = int(srcTokens[1 + 2 * j], nSrc, "source id");
      if (src === ref) throw new SceneProblem(`${where}:${nSrc}: view ${ref} lists itself as a source view`);
      sources.push(src);
    }
    pairs.set(ref, { sources, line: nSrc });
  }
  return pairs;
}

function checkCam(text, path) {
  const lines = text.split(/\r?\n/).map((l) => l.trim());
  const at = lines.indexOf("extrinsic");
  const ki = lines.indexOf("intrinsic");
  if (at < 0) throw new SceneProblem(`${path}: no 'extrinsic' line`);
  if (ki < 0) throw new SceneProblem(`${path}: no 'intrinsic' line`);
  const rows = (from, n, width) => {
    for (let r = 1; r <= n; r++) {
      const values = (lines[from + r] || "").split(/\s+/).filter(Boolean);
      if (values.length !== width || values.some((v) => !Number.isFinite(Number(v)))) {
        throw new SceneProblem(`${path}:${from + r + 1}: expected ${width} numbers`);
      }
    }
  };
  rows(at, 4, 4);
  rows(ki, 3, 3);
}

/** Photos without cameras (service/jobs.py validate_photos), after the limits and the leading bytes. */
function checkPhotos(files, photos, problems, viewsFilter) {
  const others = files.filter((f) => !f.path.startsWith("images/")).map((f) => f.path);
  if (others.length) {
    problems.push(
      `a scene without cameras (no cams/ or pair.txt) may hold only photos in images/; found ${others.slice(0, 5).join(", ")}: add the cameras and pair.txt, or remove these files`,
    );
  }
  if (viewsFilter) problems.push("params.views cannot be used with photos without cameras: view ids are given after structure from motion");
  if (photos.length < MIN_PHOTOS) {
    problems.push(`images: found ${photos.length} JPEG/PNG photo(s); structure from motion needs at least ${MIN_PHOTOS} overlapping photos of the scene`);
  }
  if (problems.length) throw new SceneProblem(problems.join("\n"));
  return { views: photos.length, selected: photos.length, photos: true };
}

/** Check a scene's files against the server's rules and limits. Returns {views, selected, photos}
 * (photos: true for photos without cameras). Throws SceneProblem listing what is wrong. */
export async function checkScene(files, limits, viewsFilter) {
  const problems = [];
  const total = files.reduce((s, f) => s + f.size, 0);
  const images = new Map();
  const cams = new Map();
  for (const f of files) {
    const m = /^images\/(\d{8})\./.exec(f.path);
    if (m) images.set(Number(m[1]), [...(images.get(Number(m[1])) || []), f]);
    const c = /^cams\/(\d{8})_cam\.txt$/.exec(f.path);
    if (c) cams.set(Number(c[1]), f);
  }
  if (files.length > limits.max_files) problems.push(`${files.length} files (the server accepts ${limits.max_files})`);
  if (total > limits.max_upload_bytes) problems.push(`${total} bytes (the server accepts ${limits.max_upload_bytes})`);
  const imageFiles = files.filter((f) => f.path.startsWith("images/"));
  if (imageFiles.length > limits.max_views) problems.push(`${imageFiles.length} views (the server accepts ${limits.max_views})`);
  const big = files.filter((f) => f.size > limits.max_file_bytes);
  if (big.length) problems.push(`${big[0].path} has ${big[0].size} bytes (the server accepts ${limits.max_file_bytes} per file)`);
  if (problems.length) throw new SceneProblem("the scene has " + problems.join("; ") + "; nothing was sent");

  for (const f of files) {
    const rule = MAGIC.find(([re]) => re.test(f.path));
    if (!rule) continue;
    const bytes = await head(f.blob, 8);
    if (!rule[1].some((magic) => magic.every((b, i) => bytes[i] === b))) problems.push(`${f.path}: not ${rule[2]}`);
  }
  const pairFile = files.find((f) => f.path === "pair.txt");
  if (isPhotoScene(files)) return checkPhotos(files, imageFiles, problems, viewsFilter);
  if (!images.size) problems.push("images/: images folder (images/{id:08d}.jpg|png) is missing; not an MVSNet scene");
  if (!cams.size) problems.push("cams/: cameras folder (cams/{id:08d}_cam.txt) is missing; not an MVSNet scene");
  if (!pairFile) problems.push("pair.txt: pair file (pair.txt) is missing; not an MVSNet scene");
  const unnamed = imageFiles.filter((f) => !/^images\/\d{8}\./.test(f.path)).map((f) => f.path);
  if (unnamed.length) {
    const shown = unnamed.slice(0, 5).join(", ") + (unnamed.length > 5 ? ` and ${unnamed.length - 5} more` : "");
    problems.push(`${shown}: a scene with cameras (cams/, pair.txt) names its images by view id (images/{id:08d}.jpg|png); rename them, or send photos alone, without cams/ and pair.txt`);
  }
  if (problems.length) throw new SceneProblem(problems.join("\n"));

  for (const [id, list] of images) {
    if (list.length > 1) problems.push(`images/: view ${id} has ${list.length} images; keep one`);
    if (!cams.has(id)) problems.push(`${list[0].path}: image has no camera file cams/${String(id).padStart(8, "0")}_cam.txt`);
  }
  for (const [id, f] of cams) {
    if (!images.has(id)) problems.push(`${f.path}: camera has no image`);
    else {
      try {
        checkCam(await f.blob.text(), f.path);
      } catch (exc) {
        problems.push(exc.message);
      }
    }
  }
  const pairs = parsePair(await pairFile.blob.text());
  for (const [ref, { sources, line }] of pairs) {
    if (!images.has(ref)) problems.push(`pair.txt: reference view ${ref} has no image in the scene`);
    const unknown = sources.filter((s) => !images.has(s));
    if (unknown.length) problems.push(`pair.txt:${line}: source view(s) ${unknown.join(", ")} of view ${ref} are not views of the scene`);
  }
  const unpaired = [...images.keys()].filter((id) => !pairs.has(id)).sort((a, b) => a - b);
  if (unpaired.length) problems.push(`pair.txt: view(s) ${unpaired.join(", ")} have images but no entry in the pair file`);
  let selected = images.size;
  if (viewsFilter) {
    const unknown = viewsFilter.filter((v) => !images.has(v));
    if (unknown.length) problems.push(`views ${unknown.join(", ")} are not views of the scene`);
    selected = viewsFilter.length;
  }
  if (problems.length) throw new SceneProblem(problems.join("\n"));
  return { views: images.size, selected };
}

// ------------------------------------------------------------------ archives and dropped folders

function tarEntries(bytes) {
  const out = [];
  const text = (a, b) => new TextDecoder().decode(bytes.subarray(a, b)).replace(/\0.*$/s, "");
  let pos = 0;
  while (pos + 512 <= bytes.length) {
    const name = text(pos, pos + 100);
    if (!name) break;
    const size = parseInt(text(pos + 124, pos + 136).trim() || "0", 8);
    const type = String.fromCharCode(bytes[pos + 156] || 48);
    const prefix = text(pos + 345, pos + 500);
    const path = (prefix ? prefix + "/" : "") + name;
    if (type === "1" || type === "2") throw new SceneProblem(`${path}: links are not allowed in a scene archive`);
    if (type === "0" || type === "\0" || type === "7") {
      out.push({ path: path.replace(/^\.\//, ""), blob: new Blob([bytes.slice(pos + 512, pos + 512 + size)]) });
    }
    pos += 512 + Math.ceil(size / 512) * 512;
  }
  return out;
}

/** The entries of a zip, tar or tar.gz archive, unpacked here. Other compressions (bz2, xz) return
 * null: the archive is then sent whole and the server unpacks it. */
export async function archiveEntries(file) {
  const name = file.name.toLowerCase();
  let bytes = new Uint8Array(await file.arrayBuffer());
  if (name.endsWith(".zip")) {
    let unpacked;
    try {
      unpacked = unzipSync(bytes);
    } catch (exc) {
      throw new SceneProblem(`${file.name}: not a readable zip archive (${exc.message})`);
    }
    return Object.entries(unpacked).map(([path, data]) => ({ path: path.replace(/^\.\//, ""), blob: new Blob([data]) }));
  }
  if (name.endsWith(".tar.gz") || name.endsWith(".tgz")) {
    const stream = new Blob([bytes]).stream().pipeThrough(new DecompressionStream("gzip"));
    bytes = new Uint8Array(await new Response(stream).arrayBuffer());
    return tarEntries(bytes);
  }
  if (name.endsWith(".tar")) return tarEntries(bytes);
  return null;
}

/** Every file under dropped items (folders are walked), as [{path, blob}] relative to the drop. */
export async function droppedEntries(items) {
  const out = [];
  const walk = async (entry, prefix) => {
    if (entry.isFile) {
      const file = await new Promise((resolve, reject) => entry.file(resolve, reject));
      out.push({ path: prefix + entry.name, blob: file });
    } else if (entry.isDirectory) {
      const reader = entry.createReader();
      for (;;) {
        const batch = await new Promise((resolve, reject) => reader.readEntries(resolve, reject));
        if (!batch.length) break;
        for (const child of batch) await walk(child, prefix + entry.name + "/");
      }
    }
  };
  const entries = [...items].map((item) => item.webkitGetAsEntry && item.webkitGetAsEntry()).filter(Boolean);
  for (const entry of entries) await walk(entry, "");
  return out;
}

/** True when the scene's files are photos without cameras (no cams/, no pair.txt): structure from motion runs first. */
export function isPhotoScene(files) {
  return files.some((f) => f.path.startsWith("images/")) && !files.some((f) => f.path.startsWith("cams/") || f.path === "pair.txt");
}

export async function sha256Hex(blob) {
  const digest = await crypto.subtle.digest("SHA-256", await blob.arrayBuffer());
  return [...new Uint8Array(digest)].map((b) => b.toString(16).padStart(2, "0")).join("");
}
