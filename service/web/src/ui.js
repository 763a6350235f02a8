// Small DOM helpers of the dashboard: elements, the problem banner, the confirmation dialog, formats.

/** el("div#id.a.b", {attrs}, ...children) */
export function el(spec, attrs = {}, ...children) {
  const [head, ...classes] = spec.split(".");
  const [tag, id] = head.split("#");
  const node = document.createElement(tag || "div");
  if (id) node.id = id;
  if (classes.length) node.className = classes.join(" ");
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else if (k === "text") node.textContent = v;
    else node.setAttribute(k, v === true ? "" : v);
  }
  for (const child of children.flat()) {
    if (child === null || child === undefined || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

/** Show an error (an ApiError carries the server's problem details) as text in the page banner. */
export function showProblem(error) {
  const box = document.getElementById("problems");
  const same = [...box.querySelectorAll(".problem-text")].find((n) => n.textContent === error.message);
  if (same) return same.parentElement; // a poll failing again says nothing new
  const item = el(
    "div.problem",
    { "data-status": error.status ?? "" },
    el("span.problem-text", { text: error.message }),
    el("button.close", { title: "Dismiss", onclick: () => item.remove(), text: "×" }),
  );
  box.append(item);
  while (box.children.length > 4) box.firstChild.remove();
  return item;
}

export function clearProblems() {
  document.getElementById("problems").replaceChildren();
}

/** A confirmation in the page (a <dialog>); resolves true when confirmed. */
export function confirmAction(text) {
  const dialog = document.getElementById("confirm");
  document.getElementById("confirm-text").textContent = text;
  return new Promise((resolve) => {
    dialog.addEventListener("close", () => resolve(dialog.returnValue === "ok"), { once: true });
    dialog.returnValue = "";
    dialog.showModal();
  });
}

export function formatSeconds(s) {
  if (s === null || s === undefined) return "–";
  if (s < 1) return "< 1 s";
  if (s < 90) return `${Math.round(s)} s`;
  if (s < 5400) return `${Math.floor(s / 60)} min ${Math.round(s % 60)} s`;
  return `${Math.floor(s / 3600)} h ${Math.round((s % 3600) / 60)} min`;
}

export function formatBytes(n) {
  if (n < 1024) return `${n} B`;
  const units = ["KiB", "MiB", "GiB", "TiB"];
  let v = n;
  let i = -1;
  do {
    v /= 1024;
    i++;
  } while (v >= 1024 && i < units.length - 1);
  return `${v.toFixed(v < 10 ? 1 : 0)} ${units[i]}`;
}

export function formatTime(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  return d.toLocaleString(undefined, { dateStyle: "short", timeStyle: "medium" });
}

export function statusBadge(status) {
  return el(`span.badge.st-${status}`, { "data-status": status, text: status });
}

export function progressBar(percent) {
  const bar = el("div.bar", { role: "progressbar", "aria-valuemin": 0, "aria-valuemax": 100 });
  const fill = el("div.fill");
  const label = el("span.bar-label");
  bar.append(fill, label);
  bar.set = (p) => {
    fill.style.width = `${Math.max(0, Math.min(100, p))}%`;
    label.textContent = `${p.toFixed(1)} %`;
    bar.setAttribute("aria-valuenow", p.toFixed(1));
  };
  bar.set(percent);
  return bar;
}

export const TERMINAL = ["succeeded", "failed", "canceled"];
