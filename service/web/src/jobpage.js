// The job page: status and progress live from the event stream, the log as it arrives, per view the
// input image with its depth and confidence maps (and error map with ground truth), the metrics,
// download links for every result, and the 3D viewer of the fused cloud.
import { ApiError, download, followEvents, getJson, objectUrl } from "./api.js";
import { mapFigure } from "./colormap.js";
import { jobActions } from "./list.js";
import { TERMINAL, el, formatBytes, formatSeconds, formatTime, progressBar, showProblem, statusBadge } from "./ui.js";
import { CloudViewer } from "./viewer.js";

const pad = (id) => String(id).padStart(8, "0");

function fmt(v) {
  if (v === null || v === undefined) return "–";
  if (typeof v === "number") return Number.isInteger(v) ? String(v) : Math.abs(v) < 1e-3 ? v.toExponential(3) : v.toFixed(4);
  if (Array.isArray(v)) return v.length ? v.join(", ") : "none";
  return String(v);
}

function keyValueTable(cls, obj) {
  return el(`table.kv.${cls}`, {}, el("tbody", {}, Object.entries(obj).map(([k, v]) => el("tr", {}, el("th", { text: k }), el("td", { text: fmt(v) })))));
}

function metricsSection(m) {
  const parts = [el("h3", { text: "Scene" }), keyValueTable("scene", m.scene)];
  if (m.depth) parts.push(el("h3", { text: "Depth against ground truth (all views)" }), keyValueTable("depth", m.depth));
  if (m.points) parts.push(el("h3", { text: "Point cloud against ground truth" }), keyValueTable("points", m.points));
  const cols = ["id", "seconds", "fusion_seconds", "kept_share", "mean_confidence", "fused_points"];
  const depthCols = m.views.some((v) => v.depth) ? ["abs_rel", "within_1pct", "within_5pct", "coverage"] : [];
  parts.push(
    el("h3", { text: "Per view" }),
    el(
      "table.metrics-views",
      {},
      el("thead", {}, el("tr", {}, [...cols, ...depthCols].map((c) => el("th", { text: c })))),
      el("tbody", {}, m.views.map((v) => el("tr", {}, cols.map((c) => el("td", { text: fmt(v[c]) })), depthCols.map((c) => el("td", { text: fmt(v.depth ? v.depth[c] : null) }))))),
    ),
  );
  if (m.fusion) parts.push(el("details", {}, el("summary", { text: "Fusion settings" }), keyValueTable("fusion", m.fusion)));
  return parts;
}

/** Structure-from-motion progress of a job of photos without cameras (api_schemas SfmStatus). */
function sfmText(s) {
  const parts = [s.step, `features ${s.features_done} / ${s.photos} photos`];
  if (s.verified_pairs !== null) parts.push(`${s.verified_pairs} verified pairs`);
  parts.push(`${s.registered} / ${s.photos} photos registered`);
  if (s.points !== null) parts.push(`${s.points} sparse points`);
  if (s.unregistered.length) parts.push(`not registered: ${s.unregistered.join(", ")}`);
  if (s.dropped.length) parts.push(`dropped: ${s.dropped.join(", ")}`);
  return [...parts, ...s.warnings].join(" · ");
}

export function renderJob(root, jobId, navigate) {
  const head = el("div.job-head");
  const bar = progressBar(0);
  const facts = el("dl.facts");
  const log = el("pre#log.log");
  const views = el("div#views.view-list");
  const metrics = el("div#metrics.metrics", {}, el("p.muted", { text: "The metrics appear when the job has succeeded." }));
  const downloads = el("ul#downloads.downloads");
  const viewerBox = el("div#viewer.viewer-box", {}, el("p.muted", { text: "The point cloud appears when the job has succeeded." }));
  const section = el(
      "section.job",
      { "data-job": jobId },
      head,
      bar,
      facts,
      el("h2", { text: "Log" }),
      log,
      el("h2", { text: "Views" }),
      views,
      el("h2", { text: "3D view of the fused cloud" }),
      viewerBox,
      el("h2", { text: "Metrics" }),
      metrics,
      el("h2", { text: "Downloads" }),
      downloads,
  );
  root.replaceChildren(section);
  const shownViews = new Set();
  let inputs = null; // path -> file
  let artifactNames = []; // the job's artifacts, as last listed
  let job = null;
  let finished = false;
  let viewer = null;
  let stopped = false;

  let headState = null; // what the header shows: rebuilt only when it changes, so a click is never lost
  const showJob = (j) => {
    job = j;
    const state = `${j.status}/${j.cancel_requested}`;
    if (state !== headState) {
      headState = state;
      head.replaceChildren(
        el("h1", {}, "Job ", el("code", { text: j.id }), " ", statusBadge(j.status)),
        el("div.job-actions", {}, jobActions(j, (gone) => (gone ? navigate("#/") : reload()))),
      );
    }
    bar.set(j.percent);
    section.dataset.status = j.status;
    section.dataset.percent = String(j.percent);
    const items = {
      stage: j.stage,
      views: `${j.views_done} / ${j.views_total}`,
      ETA: j.status === "running" ? formatSeconds(j.eta_seconds) : "–",
      created: formatTime(j.created_at),
      finished: formatTime(j.finished_at),
      "total time": formatSeconds(j.timings.total_seconds),
      "mean view time": formatSeconds(j.timings.mean_view_seconds),
      input: `${j.input.files} files, ${formatBytes(j.input.bytes)}`,
      parameters: Object.entries(j.params).map(([k, v]) => `${k}=${v === null ? "all" : v}`).join(" "),
      expires: formatTime(j.expires_at),
    };
    if (j.sfm) items["structure from motion"] = sfmText(j.sfm);
    facts.replaceChildren(...Object.entries(items).flatMap(([k, v]) => [el("dt", { text: k }), el("dd", { "data-fact": k, text: v })]));
    if (j.error) facts.append(el("dt", { text: "error" }), el("dd.error", { text: j.error }));
  };

  const loadInputs = async () => {
    if (inputs) return inputs;
    inputs = new Map((await getJson(`/jobs/${jobId}/files`)).map((f) => [f.path, f]));
    return inputs;
  };

  const imageOf = async (viewId) => {
    const files = await loadInputs();
    const path = [...files.keys()].find((p) => p.startsWith(`images/${pad(viewId)}.`));
    // Photos without cameras: the view's image is the SfM scene's undistorted photo (artifact sfm/images/).
    const sfm = path ? null : artifactNames.find((n) => n.startsWith(`sfm/images/${pad(viewId)}.`));
    if (!path && !sfm) return el("p.muted", { text: "no input image" });
    const { url } = await objectUrl(path ? `/jobs/${jobId}/inputs/${path}` : `/jobs/${jobId}/artifacts/${sfm}`);
    const img = el("img.input", { src: url, alt: `input image of view ${viewId}` });
    await img.decode().catch(() => {});
    const caption = path ? `input ${path}` : `${sfm} (undistorted by structure from motion)`;
    return el("figure.map-figure", { "data-kind": "image" }, img, el("div.scale"), el("figcaption", { text: caption }));
  };

  const showView = async (viewId) => {
    if (shownViews.has(viewId)) return;
    shownViews.add(viewId);
    const card = el("div.view-card", { "data-view": viewId }, el("h3", { text: `View ${viewId}` }));
    views.append(card);
    const files = await loadInputs();
    const parts = [
      imageOf(viewId),
      mapFigure(`/jobs/${jobId}/depth/${viewId}?format=png`, "depth", "depth"),
      mapFigure(`/jobs/${jobId}/confidence/${viewId}?format=png`, "confidence", "confidence"),
    ];
    if (files.has(`gt_depths/${pad(viewId)}.pfm`)) parts.push(mapFigure(`/jobs/${jobId}/error/${viewId}?format=png`, "error", "error against ground truth"));
    for (const part of parts) {
      try {
        card.append(await part);
      } catch (exc) {
        card.append(el("p.error", { text: exc.message }));
      }
    }
    card.dataset.loaded = "true";
  };

  const refreshArtifacts = async () => {
    let list;
    try {
      list = (await getJson(`/jobs/${jobId}/artifacts`)).items;
    } catch (exc) {
      if (!(exc instanceof ApiError && exc.status === 404)) showProblem(exc);
      return [];
    }
    artifactNames = list.map((a) => a.name);
    const ids = [...new Set(list.filter((a) => a.kind === "depth" && a.view_id !== null).map((a) => a.view_id))].sort((a, b) => a - b);
    for (const id of ids) await showView(id);
    downloads.replaceChildren(
      ...list.map((a) =>
        el(
          "li",
          {},
          el("a", {
            href: `/jobs/${jobId}/artifacts/${a.name}`,
            "data-artifact": a.name,
            text: a.name,
            onclick: (e) => {
              e.preventDefault();
              download(`/jobs/${jobId}/artifacts/${a.name}`, a.name.split("/").pop()).catch(showProblem);
            },
          }),
          el("span.muted", { text: ` ${a.kind}, ${formatBytes(a.size)}` }),
        ),
      ),
    );
    return list;
  };

  const finish = async () => {
    if (finished) return;
    finished = true;
    const list = await refreshArtifacts();
    if (job && job.status === "succeeded") {
      try {
        metrics.replaceChildren(...metricsSection(await getJson(`/jobs/${jobId}/metrics`)));
      } catch (exc) {
        metrics.replaceChildren(el("p.error", { text: exc.message }));
      }
      if (list.some((a) => a.name === "points.ply") && !stopped) {
        const files = await loadInputs();
        viewer = new CloudViewer(viewerBox, jobId, { hasGt: files.has("gt_points.ply") });
        viewer.load().catch((exc) => showProblem(exc));
      }
    } else {
      metrics.replaceChildren(el("p.muted", { text: `The job ${job ? job.status : "ended"}: no metrics.` }));
      viewerBox.replaceChildren(el("p.muted", { text: "No point cloud." }));
    }
  };

  let lastViews = -1;
  const controller = followEvents(
    jobId,
    async (event) => {
      if (stopped) return;
      if (event.event === "log") {
        const l = event.data;
        log.append(el(`span.log-line.lv-${l.level}`, { text: `${l.time.slice(11, 19)} ${l.level.padEnd(7)} ${l.message}\n` }));
        log.scrollTop = log.scrollHeight;
      } else if (event.event === "progress") {
        showJob(event.data);
        if (event.data.views_done !== lastViews) {
          lastViews = event.data.views_done;
          refreshArtifacts();
        }
      } else if (event.event === "end") {
        if (event.data.status === "deleted") {
          head.append(el("p.error", { text: "This job was deleted." }));
          return;
        }
        await reload();
        finish();
      }
    },
    (exc) => {
      showProblem(exc);
      head.replaceChildren(el("h1", {}, "Job ", el("code", { text: jobId })), el("p.error", { text: exc.message }));
    },
  );
  const reload = async () => {
    if (stopped) return;
    try {
      showJob(await getJson(`/jobs/${jobId}`));
      if (TERMINAL.includes(job.status)) finish();
    } catch (exc) {
      showProblem(exc);
    }
  };
  reload();
  return () => {
    stopped = true;
    controller.abort();
    if (viewer) viewer.dispose();
  };
}
