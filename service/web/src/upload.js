// Submitting a checked scene like `nr2 submit` does: create the job with an Idempotency-Key remembered
// in local storage, upload the files one by one (each with its SHA-256), and commit. An interrupted
// upload of the same scene with the same parameters resumes: the server is asked which files it holds
// (GET /jobs/{id}/files) and only the missing or changed ones are sent.
import { api, authHeaders, errorOf, getJson } from "./api.js";
import { sha256Hex } from "./scene.js";

const STATE_PREFIX = "nr2.upload.";

function randomKey() {
  const bytes = crypto.getRandomValues(new Uint8Array(16));
  return "nr2-dashboard-" + [...bytes].map((b) => b.toString(16).padStart(2, "0")).join("");
}

async function fingerprint(files, params) {
  const text = JSON.stringify({ params, files: files.map((f) => [f.path, f.size, f.sha256]) });
  if (crypto.subtle) return sha256Hex(new Blob([text]));
  let h = 0;
  for (let i = 0; i < text.length; i++) h = (h * 31 + text.charCodeAt(i)) | 0;
  return `${text.length}-${h}`;
}

function putFile(jobId, file, onProgress) {
  // XMLHttpRequest: fetch reports no upload progress.
  return new Promise((resolve, reject) => {
    const path = `/jobs/${encodeURIComponent(jobId)}/files/${file.path.split("/").map(encodeURIComponent).join("/")}`;
    const xhr = new XMLHttpRequest();
    xhr.open("PUT", path);
    const headers = authHeaders({ "Content-Type": "application/octet-stream" });
    if (file.sha256) headers["X-Content-SHA256"] = file.sha256;
    for (const [k, v] of Object.entries(headers)) xhr.setRequestHeader(k, v);
    xhr.upload.onprogress = (e) => onProgress(e.loaded);
    xhr.onload = async () => {
      if (xhr.status < 400) return resolve();
      const response = new Response(xhr.responseText, {
        status: xhr.status,
        statusText: xhr.statusText,
        headers: { "content-type": xhr.getResponseHeader("content-type") || "" },
      });
      reject(await errorOf(response, "PUT", path));
    };
    xhr.onerror = () => reject(Object.assign(new Error(`PUT ${path}: the connection failed`), { retry: true }));
    xhr.send(file.blob);
  });
}

/** Upload files and commit. onProgress({sent, total, file, done, of}); say(text) for notes.
 * Returns the committed job. */
export async function submitFiles(files, params, { onProgress, say }) {
  for (const f of files) f.sha256 = crypto.subtle ? await sha256Hex(f.blob) : null;
  const stateKey = STATE_PREFIX + (await fingerprint(files, params));
  let state = JSON.parse(localStorage.getItem(stateKey) || "null");
  let job = null;
  if (state && state.jobId) {
    try {
      job = await getJson(`/jobs/${state.jobId}`);
    } catch (exc) {
      if (exc.status !== 404) throw exc;
      say(`the interrupted upload's job ${state.jobId} is gone from the server; starting over`);
    }
    if (job && job.status !== "uploading") {
      localStorage.removeItem(stateKey);
      if (["queued", "running", "succeeded"].includes(job.status)) {
        say(`this scene was already submitted as job ${job.id} (${job.status})`);
        return job;
      }
      job = null;
    }
  }
  if (!job) {
    state = { idempotencyKey: randomKey(), jobId: null };
    localStorage.setItem(stateKey, JSON.stringify(state)); // before the create: a lost answer is recovered by the key
    job = await (await api("/jobs", { method: "POST", json: { params }, headers: { "Idempotency-Key": state.idempotencyKey } })).json();
    state.jobId = job.id;
    localStorage.setItem(stateKey, JSON.stringify(state));
  }
  const remote = new Map((await getJson(`/jobs/${job.id}/files`)).map((f) => [f.path, f]));
  const toSend = files.filter((f) => {
    const r = remote.get(f.path);
    return !r || (f.sha256 ? r.sha256 !== f.sha256 : r.size !== f.size);
  });
  const already = files.length - toSend.length;
  if (already) say(`resuming the upload of job ${job.id}: ${already} of ${files.length} files already sent`);
  const total = toSend.reduce((s, f) => s + f.size, 0);
  let finished = 0;
  const partial = new Map();
  const report = (file) => {
    const sent = finished + [...partial.values()].reduce((s, v) => s + v, 0);
    onProgress({ sent, total, file, done: files.length - toSend.length + doneCount, of: files.length, jobId: job.id });
  };
  let doneCount = 0;
  const queue = [...toSend];
  const worker = async () => {
    while (queue.length) {
      const file = queue.shift();
      for (let attempt = 1; ; attempt++) {
        try {
          await putFile(job.id, file, (loaded) => {
            partial.set(file.path, loaded);
            report(file.path);
          });
          break;
        } catch (exc) {
          partial.delete(file.path);
          if (!exc.retry || attempt >= 4) throw exc;
          say(`${file.path}: ${exc.message}; trying again (${attempt} of 3)`);
          await new Promise((r) => setTimeout(r, 500 * 2 ** attempt));
        }
      }
      partial.delete(file.path);
      finished += file.size;
      doneCount += 1;
      report(file.path);
    }
  };
  report(null);
  await Promise.all([worker(), worker(), worker()]);
  const committed = await (await api(`/jobs/${job.id}/commit`, { method: "POST" })).json();
  localStorage.removeItem(stateKey);
  return committed;
}

/** An archive the browser cannot unpack (bz2, xz): one multipart request, the server unpacks it. */
export function submitArchive(file, params, { onProgress }) {
  return new Promise((resolve, reject) => {
    const form = new FormData();
    form.append("params", JSON.stringify(params));
    form.append("scene", file, file.name);
    const xhr = new XMLHttpRequest();
    xhr.open("POST", "/jobs");
    for (const [k, v] of Object.entries(authHeaders({ "Idempotency-Key": randomKey() }))) xhr.setRequestHeader(k, v);
    xhr.upload.onprogress = (e) => onProgress({ sent: e.loaded, total: e.total || file.size, file: file.name, done: 0, of: 1 });
    xhr.onload = async () => {
      const response = new Response(xhr.responseText, {
        status: xhr.status,
        headers: { "content-type": xhr.getResponseHeader("content-type") || "" },
      });
      if (xhr.status < 400) resolve(await response.json());
      else reject(await errorOf(response, "POST", "/jobs"));
    };
    xhr.onerror = () => reject(new Error("POST /jobs: the connection failed"));
    xhr.send(form);
  });
}
