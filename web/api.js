// The daemon's HTTP API v1, with its problem+json errors turned into exceptions.

let token = localStorage.getItem("hilare-token") || "";

export function setToken(t) {
  token = t;
  localStorage.setItem("hilare-token", t);
}

function headers(extra) {
  const h = { ...extra };
  if (token) h.Authorization = `Bearer ${token}`;
  return h;
}

/** An error carrying the API's own message. */
export class ApiError extends Error {
  constructor(status, detail) {
    super(detail);
    this.status = status;
  }
}

/** Path of a robot's resource: `/api/v1/robots/ID` and `rest` (e.g. "/plan"). */
export function robotPath(id, rest = "") {
  return `/api/v1/robots/${encodeURIComponent(id)}${rest}`;
}

/** Whether requests carry a token (links then need it too, see openWithToken). */
export function hasToken() {
  return Boolean(token);
}

/** Opens a guarded file (a figure or log) in a new tab with the token sent, as a plain link cannot. */
export async function openWithToken(path, filename) {
  const resp = await fetch(path, { headers: headers({}) });
  if (!resp.ok) throw new ApiError(resp.status, `${resp.status}: ${await resp.text()}`);
  const url = URL.createObjectURL(await resp.blob());
  const a = document.createElement("a");
  a.href = url;
  if (filename) a.download = filename; else a.target = "_blank";
  a.click();
  setTimeout(() => URL.revokeObjectURL(url), 60000);
}

/** Calls the API; a problem+json answer becomes an ApiError with the API's own message. */
export async function call(method, path, body) {
  const init = { method, headers: headers(body === undefined ? {} : { "content-type": "application/json" }) };
  if (body !== undefined) init.body = JSON.stringify(body);
  let resp;
  try {
    resp = await fetch(path, init);
  } catch (e) {
    throw new ApiError(0, `cannot reach the daemon: ${e.message}`);
  }
  const text = await resp.text();
  let data = null;
  try { data = text ? JSON.parse(text) : null; } catch { data = null; }
  if (!resp.ok) {
    const detail = (data && data.detail) || text || resp.statusText;
    throw new ApiError(resp.status, `${resp.status} ${data && data.title ? data.title : ""}: ${detail}`.trim());
  }
  return data;
}

/** Follows a robot's Server-Sent Events; fetch-based so the token header can be sent.
 *  After a drop it reconnects with the last event id, and the server replays the
 *  plan, run, link and event messages missed meanwhile. */
export function follow(id, onEvent, onState) {
  const ctrl = new AbortController();
  let lastId = null;
  (async () => {
    while (!ctrl.signal.aborted) {
      try {
        const extra = lastId === null ? {} : { "Last-Event-ID": lastId };
        const resp = await fetch(`/api/v1/robots/${encodeURIComponent(id)}/telemetry`, { headers: headers(extra), signal: ctrl.signal });
        if (!resp.ok) throw new Error(`${resp.status}`);
        onState(true);
        const reader = resp.body.getReader();
        const dec = new TextDecoder();
        let buf = "";
        for (;;) {
          const { value, done } = await reader.read();
          if (done) break;
          buf += dec.decode(value, { stream: true });
          let end;
          while ((end = buf.indexOf("\n\n")) >= 0) {
            const block = buf.slice(0, end);
            buf = buf.slice(end + 2);
            const idLine = block.split("\n").find((l) => l.startsWith("id: "));
            if (idLine) lastId = idLine.slice(4);
            const data = block.split("\n").filter((l) => l.startsWith("data: ")).map((l) => l.slice(6)).join("\n");
            if (data) {
              try { onEvent(JSON.parse(data)); } catch { /* keep-alive comments and partial data */ }
            }
          }
        }
      } catch (e) {
        if (ctrl.signal.aborted) return;
      }
      onState(false);
      await new Promise((r) => setTimeout(r, 1000));
    }
  })();
  return () => ctrl.abort();
}
