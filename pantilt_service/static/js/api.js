// REST client for /api/v1: bearer token from sessionStorage, JSON errors turned into
// ApiError carrying the service's "detail", and on-screen toasts.

export const BASE = "/api/v1";
const TOKEN_KEY = "pantilt.token";

export class ApiError extends Error {
  constructor(status, detail, code) {
    super(detail || `HTTP ${status}`);
    this.status = status;
    this.detail = detail;
    this.code = code;
  }
}

export function getToken() { return sessionStorage.getItem(TOKEN_KEY) || ""; }
export function setToken(t) {
  if (t) sessionStorage.setItem(TOKEN_KEY, t); else sessionStorage.removeItem(TOKEN_KEY);
}

// Listeners told when the service answers 401 (the page then asks for a token).
const unauthorizedListeners = [];
export function onUnauthorized(fn) { unauthorizedListeners.push(fn); }

/**
 * path with a one-use ?ticket= for what a browser opens without headers (EventSource): the token
 * itself never goes into a URL, which proxies and logs keep. The ticket is asked for this path and
 * opens nothing else. Without a token, path as it is.
 */
export async function withTicket(path) {
  if (!getToken()) return path;
  const t = await api("/tickets", { method: "POST", body: { path: path.split("?")[0] } });
  return path + (path.includes("?") ? "&" : "?") + "ticket=" + encodeURIComponent(t.ticket);
}

function detailText(body, status) {
  if (!body) return `HTTP ${status}`;
  const d = body.detail;
  if (typeof d === "string") return d;
  // FastAPI validation errors: [{loc, msg}, ...]
  if (Array.isArray(d)) return d.map((e) => `${(e.loc || []).filter((x) => x !== "body").join(".")}: ${e.msg}`).join("; ");
  if (d) return JSON.stringify(d);
  return body.error || `HTTP ${status}`;
}

/**
 * Call the API. Resolves with the parsed JSON (or a Blob when opts.blob), rejects with
 * ApiError. opts: method, body (JSON-serialised), timeout (ms), blob, signal.
 */
export async function api(path, opts = {}) {
  const res = await request(path, opts);
  if (opts.blob) return res.blob();
  if (res.status === 204) return null;
  const type = res.headers.get("content-type") || "";
  return type.includes("json") ? res.json() : res.text();
}

/**
 * The response of a streaming GET (its body still to read), the token in the Authorization header.
 * opts.timeout bounds the wait for the response to start; opts.signal ends the stream.
 */
export function openStream(path, opts = {}) { return request(path, opts); }

async function request(path, opts) {
  const headers = {};
  const t = getToken();
  if (t) headers["Authorization"] = "Bearer " + t;
  let body;
  if (opts.body !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(opts.body);
  }
  const ctl = new AbortController();
  const timer = setTimeout(() => ctl.abort(), opts.timeout || 10000);
  if (opts.signal) {
    if (opts.signal.aborted) ctl.abort();
    opts.signal.addEventListener("abort", () => ctl.abort());
  }
  let res;
  try {
    res = await fetch(BASE + path, { method: opts.method || "GET", headers, body, signal: ctl.signal, cache: "no-store" });
  } catch (e) {
    clearTimeout(timer);
    throw new ApiError(0, e.name === "AbortError" ? `no answer from the service (${path})` : `service unreachable (${e.message})`, "network");
  }
  clearTimeout(timer);
  if (res.status === 401) unauthorizedListeners.forEach((fn) => fn());
  if (!res.ok) {
    let payload = null;
    try { payload = await res.json(); } catch (_) { /* not JSON */ }
    throw new ApiError(res.status, detailText(payload, res.status), payload && payload.error);
  }
  return res;
}

/**
 * Server-Sent Events on path, reconnecting; returns {close()}. Without a token EventSource reconnects
 * by itself. With one, its ticket is spent: each reconnect asks a new ticket and resumes after the
 * last event seen (`since=`, for the streams that take it; a run's stream replays, and its handlers
 * take repeats).
 */
export function events(path, onEvent, onState) {
  let src = null, closed = false, lastId = null, timer = null;
  const resumable = path.startsWith("/events");
  const open = async () => {
    let url = BASE + path;
    if (lastId !== null && resumable) url = `${BASE}/events?since=${encodeURIComponent(lastId)}`;
    try { url = await withTicket(url); } catch (_) {
      if (onState) onState(false);
      if (!closed) timer = setTimeout(open, 3000);
      return;
    }
    if (closed) return;
    const s = src = new EventSource(url);
    s.onmessage = (m) => {
      if (m.lastEventId) lastId = m.lastEventId;
      let ev;
      try { ev = JSON.parse(m.data); } catch (_) { return; }
      onEvent(ev);
    };
    s.onopen = () => onState && onState(true);
    s.onerror = () => {
      if (onState) onState(false);
      if (!getToken() && s.readyState !== EventSource.CLOSED) return;   // EventSource retries itself
      s.close();
      if (!closed && src === s) timer = setTimeout(open, 1000);
    };
  };
  open();
  return { close() { closed = true; clearTimeout(timer); if (src) src.close(); } };
}

// -- toasts ---------------------------------------------------------------------------------

// the control last pressed: a jog button takes no focus (its pointerdown is cancelled)
let lastPressed = null;
document.addEventListener("pointerdown", (e) => { lastPressed = e.target; }, true);

/** In one column, toasts go to the half of the screen away from the control just used (css/app.css). */
function placeToasts(box) {
  const focused = document.activeElement && document.activeElement !== document.body ? document.activeElement : null;
  const el = focused || lastPressed;
  const r = el && el.isConnected ? el.getBoundingClientRect() : null;
  box.classList.toggle("top", !!r && (r.top + r.bottom) / 2 > window.innerHeight / 2);
}

/** action: {label, run} for a button in the toast (an undo); the toast then stays 10 s. */
export function toast(message, kind = "info", title = "", action = null) {
  const box = document.getElementById("toasts");
  if (!box) return;
  const el = document.createElement("div");
  el.className = "toast " + kind;
  if (title) {
    const b = document.createElement("b");
    b.textContent = title;
    el.appendChild(b);
  }
  el.appendChild(document.createTextNode(message));
  if (action) {
    const b = document.createElement("button");
    b.className = "small toast-action";
    b.textContent = action.label;
    b.addEventListener("click", (e) => { e.stopPropagation(); el.remove(); action.run(); });
    el.appendChild(b);
  }
  placeToasts(box);
  box.appendChild(el);
  while (box.children.length > 3) box.firstChild.remove();
  setTimeout(() => el.remove(), action ? 10000 : kind === "error" ? 8000 : 4000);
  el.addEventListener("click", () => el.remove());
}

/** Show a refusal: the service's detail text and its status. */
export function showError(e, what = "") {
  if (e instanceof ApiError) {
    const head = (what ? what + ": " : "") + (e.status ? `refused (${e.status}${e.code ? " " + e.code : ""})` : "failed");
    toast(e.detail, "error", head);
  } else {
    toast(String(e && e.message ? e.message : e), "error", what || "error");
  }
}

/** Run an action, toasting any refusal; resolves with its value or undefined. */
export async function attempt(what, fn) {
  try { return await fn(); } catch (e) { showError(e, what); return undefined; }
}
