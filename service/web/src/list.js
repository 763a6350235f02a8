// The job list: status, stage, views, percent and ETA, live from each active job's event stream;
// a status filter; cancel and delete after a confirmation.
import { api, followEvents, getJson } from "./api.js";
import { TERMINAL, confirmAction, el, formatSeconds, formatTime, progressBar, showProblem, statusBadge } from "./ui.js";

const STATUSES = ["", "uploading", "queued", "running", "succeeded", "failed", "canceled"];
const MAX_STREAMS = 4; // a browser keeps about 6 connections per server: leave room for the rest

export function jobActions(job, after) {
  const cancel = el("button.cancel", {
    text: "Cancel",
    "data-action": "cancel",
    disabled: TERMINAL.includes(job.status) || job.cancel_requested,
    onclick: async () => {
      if (!(await confirmAction(`Cancel job ${job.id}? A running job stops after its current view.`))) return;
      try {
        await api(`/jobs/${job.id}/cancel`, { method: "POST" });
      } catch (exc) {
        showProblem(exc);
      }
      after();
    },
  });
  const remove = el("button.delete.danger", {
    text: "Delete",
    "data-action": "delete",
    onclick: async () => {
      if (!(await confirmAction(`Delete job ${job.id} and all its files? This cannot be undone.`))) return;
      try {
        await api(`/jobs/${job.id}`, { method: "DELETE" });
      } catch (exc) {
        showProblem(exc);
      }
      after(true);
    },
  });
  return [cancel, remove];
}

export function renderList(root) {
  const params = new URLSearchParams(location.hash.split("?")[1] || "");
  const filter = el("select#status-filter", { "aria-label": "Status" }, STATUSES.map((s) => el("option", { value: s, text: s || "all" })));
  filter.value = params.get("status") || "";
  const count = el("span.count");
  const body = el("tbody");
  const table = el(
    "table.jobs",
    {},
    el("thead", {}, el("tr", {}, ["Job", "Created", "Status", "Stage", "Views", "Progress", "ETA", ""].map((h) => el("th", { text: h })))),
    body,
  );
  root.replaceChildren(
    el("section.list", {}, el("div.toolbar", {}, el("h1", { text: "Jobs" }), el("label", {}, "Status ", filter), count, el("a.button", { href: "#/new", text: "New job" })), table),
  );
  const rows = new Map(); // id -> {tr, update}
  const streams = new Map(); // id -> AbortController
  let timer = null;
  let stopped = false;

  const row = (job) => {
    const bar = progressBar(job.percent);
    const cells = {
      status: el("td.status"),
      stage: el("td.stage"),
      views: el("td.views"),
      eta: el("td.eta"),
      actions: el("td.actions"),
    };
    const tr = el(
      "tr",
      { "data-job": job.id },
      el("td.id", {}, el("a", { href: `#/jobs/${job.id}`, text: job.id })),
      el("td.created", { text: formatTime(job.created_at) }),
      cells.status,
      cells.stage,
      cells.views,
      el("td.progress", {}, bar),
      cells.eta,
      cells.actions,
    );
    let actionsState = null; // the buttons are rebuilt only when what they offer changes: no lost clicks
    const update = (j) => {
      cells.status.replaceChildren(statusBadge(j.status), j.cancel_requested && !TERMINAL.includes(j.status) ? " (cancel requested)" : "");
      const sfm = j.sfm && j.stage === "sfm" ? j.sfm : null; // photos without cameras: as the CLI shows it
      cells.stage.textContent = sfm ? `sfm ${sfm.step}` : j.stage;
      cells.views.textContent = sfm ? `photos ${sfm.registered} / ${sfm.photos}` : `${j.views_done} / ${j.views_total}`;
      cells.eta.textContent = j.status === "running" ? formatSeconds(j.eta_seconds) : "–";
      bar.set(j.percent);
      const state = `${j.status}/${j.cancel_requested}`;
      if (state !== actionsState) {
        actionsState = state;
        cells.actions.replaceChildren(...jobActions(j, () => refresh()));
      }
      tr.dataset.status = j.status;
      tr.dataset.percent = String(j.percent);
    };
    update(job);
    return { tr, update };
  };

  const follow = (job) => {
    if (streams.has(job.id) || TERMINAL.includes(job.status) || streams.size >= MAX_STREAMS) return;
    const controller = followEvents(
      job.id,
      (event) => {
        if (event.event === "progress" && rows.has(job.id)) rows.get(job.id).update(event.data);
        if (event.event === "end") {
          streams.delete(job.id);
          refresh();
        }
      },
      () => streams.delete(job.id),
    );
    streams.set(job.id, controller);
  };

  const refresh = async () => {
    if (stopped) return;
    clearTimeout(timer);
    try {
      const query = filter.value ? `?status=${filter.value}&limit=200` : "?limit=200";
      const page = await getJson(`/jobs${query}`);
      count.textContent = `${page.total} job${page.total === 1 ? "" : "s"}`;
      const seen = new Set();
      const ordered = [];
      for (const job of page.items) {
        seen.add(job.id);
        if (!rows.has(job.id)) rows.set(job.id, row(job));
        else rows.get(job.id).update(job);
        ordered.push(rows.get(job.id).tr);
        follow(job);
      }
      for (const [id, r] of rows) {
        if (!seen.has(id)) {
          r.tr.remove();
          rows.delete(id);
          streams.get(id)?.abort();
          streams.delete(id);
        }
      }
      body.replaceChildren(...ordered);
      if (!page.items.length) body.append(el("tr.empty", {}, el("td", { colspan: 8, text: "No jobs yet: submit one with New job." })));
    } catch (exc) {
      showProblem(exc);
    }
    // Jobs created elsewhere, and active jobs beyond the streamed ones, appear by polling.
    timer = setTimeout(refresh, 5000);
  };
  filter.addEventListener("change", () => {
    history.replaceState(null, "", filter.value ? `#/?status=${filter.value}` : "#/");
    refresh();
  });
  refresh();
  return () => {
    stopped = true;
    clearTimeout(timer);
    for (const c of streams.values()) c.abort();
  };
}
