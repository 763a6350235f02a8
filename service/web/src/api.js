// The API as the dashboard calls it: the key from session storage on every request, problem-details
// bodies turned into readable errors, and the server-sent event stream read through fetch (EventSource
// cannot send the X-API-Key header).

const KEY_STORAGE = "nr2.apiKey";

export function apiKey() {
  return sessionStorage.getItem(KEY_STORAGE) || "";
}

export function setApiKey(value) {
  if (value) sessionStorage.setItem(KEY_STORAGE, value);
  else sessionStorage.removeItem(KEY_STORAGE);
}

/** An error answer of the API: `status`, the problem body (RFC 9457) when there was one, and a message
 * made of its title, detail and invalid fields, as the CLI prints it. */
export class ApiError extends Error {
  constructor(status, problem, method, path, text) {
    super(text);
    this.status = status;
    this.problem = problem;
    this.method = method;
    this.path = path;
  }
}

export function authHeaders(extra = {}) {
  const headers = { ...extra };
  const key = apiKey();
  if (key) headers["X-API-Key"] = key;
  return headers;
}

export async function errorOf(response, method, path) {
  let problem = null;
  const type = response.headers.get("content-type") || "";
  let text = "";
  if (type.includes("json")) {
    try {
      problem = await response.json();
    } catch {
      problem = null;
    }
  } else {
    text = (await response.text().catch(() => "")).trim().split("\n")[0].slice(0, 200);
  }
  let message;
  if (problem && (problem.title || problem.detail)) {
    message = `${problem.title || "Error"}: ${problem.detail || ""}`;
    if (Array.isArray(problem.errors) && problem.errors.length) {
      message += " (" + problem.errors.map((e) => `${(e.loc || []).join(".")}: ${e.msg}`).join("; ") + ")";
    }
  } else {
    message = `${response.statusText || "Error"}${text ? ": " + text : ""}`;
  }
  return new ApiError(response.status, problem, method, path, `${method} ${path} -> HTTP ${response.status}: ${message}`);
}

/** fetch with the key; throws ApiError for an error status or an unreachable server. */
export async function api(path, { method = "GET", json, body, headers = {}, signal } = {}) {
  const init = { method, headers: authHeaders(headers), signal };
  if (json !== undefined) {
    init.body = JSON.stringify(json);
    init.headers["Content-Type"] = "application/json";
  } else if (body !== undefined) {
    init.body = body;
  }
  let response;
  try {
    response = await fetch(path, init);
  } catch (exc) {
    if (exc.name === "AbortError") throw exc;
    throw new ApiError(0, null, method, path, `${method} ${path}: cannot reach the nr2 server (${exc.message})`);
  }
  if (!response.ok) throw await errorOf(response, method, path);
  return response;
}

export async function getJson(path, options) {
  return (await api(path, options)).json();
}

/** A blob URL of a download (images need the key too, which an <img src> cannot send). */
export async function objectUrl(path) {
  const response = await api(path);
  const blob = await response.blob();
  return { url: URL.createObjectURL(blob), response };
}

/** Save a download under its own name, sending the key (a plain link could not). */
export async function download(path, name) {
  const { url } = await objectUrl(path);
  const a = document.createElement("a");
  a.href = url;
  a.download = name;
  document.body.append(a);
  a.click();
  a.remove();
  setTimeout(() => URL.revokeObjectURL(url), 60000);
}

function parseEvent(block) {
  const event = { event: "message", data: "", id: null, retry: null };
  let any = false;
  for (const line of block.split("\n")) {
    if (!line || line.startsWith(":")) continue;
    const colon = line.indexOf(":");
    const field = colon < 0 ? line : line.slice(0, colon);
    const value = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
    if (field === "event") event.event = value;
    else if (field === "data") event.data += (event.data ? "\n" : "") + value;
    else if (field === "id") event.id = value;
    else if (field === "retry") event.retry = Number(value);
    any = true;
  }
  return any && event.event !== "message" ? event : event.retry !== null ? { ...event, event: "retry" } : null;
}

/** Follow GET /jobs/{id}/events: calls onEvent({event, data (parsed JSON), id}) for progress, log and end;
 * reconnects with Last-Event-ID after a dropped connection; stops at `end`, on abort, or on an error
 * answer (given to onError). Returns an AbortController. */
export function followEvents(jobId, onEvent, onError) {
  const controller = new AbortController();
  const path = `/jobs/${encodeURIComponent(jobId)}/events`;
  let lastId = null;
  let retryMs = 1000;
  const run = async () => {
    for (;;) {
      try {
        const headers = { Accept: "text/event-stream" };
        if (lastId) headers["Last-Event-ID"] = lastId;
        const response = await api(path, { headers, signal: controller.signal });
        const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
        let buffer = "";
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buffer += value.replace(/\r\n/g, "\n");
          let cut;
          while ((cut = buffer.indexOf("\n\n")) >= 0) {
            const event = parseEvent(buffer.slice(0, cut));
            buffer = buffer.slice(cut + 2);
            if (!event) continue;
            if (event.retry) retryMs = event.retry;
            if (event.event === "retry") continue;
            if (event.id) lastId = event.id;
            onEvent({ event: event.event, id: event.id, data: event.data ? JSON.parse(event.data) : null });
            if (event.event === "end") return;
          }
        }
      } catch (exc) {
        if (controller.signal.aborted) return;
        if (exc instanceof ApiError && exc.status >= 400 && exc.status < 500) {
          if (onError) onError(exc);
          return;
        }
      }
      if (controller.signal.aborted) return;
      await new Promise((resolve) => setTimeout(resolve, retryMs));
    }
  };
  run();
  return controller;
}
