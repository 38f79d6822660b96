// Diagnostics: the selected head's recent serial frames and the event log (errors,
// link up/down, moves, calibration progress) from the service's event stream.

import { api, showError } from "./api.js";
import { state, bus, $, h, selectedHead } from "./state.js";

const MAX_EVENTS = 300;
const log = [];
const links = new Map();   // head -> {down, up}
let framesTimer = null;
let framesError = false;

const PROBLEMS = new Set(["link_down", "move_aborted", "error", "failed"]);
const NOTICES = new Set(["link_up"]);

function describe(ev) {
  if (ev.type === "calibration") {
    const e = ev.event;
    if (typeof e === "string") return `${e} ${ev.calibration || ""}`.trim();
    if (e && typeof e === "object") {
      const bits = [ev.run, e.type, e.index !== undefined ? `station ${e.index}` : null,
        Number.isFinite(e.progress) ? `${Math.round(e.progress * 100)} %` : null, e.state, e.error, e.calibration];
      return bits.filter((b) => b !== null && b !== undefined && b !== "").join(" · ");
    }
  }
  const skip = new Set(["type", "head", "time"]);
  const parts = [];
  for (const [k, v] of Object.entries(ev)) {
    if (skip.has(k) || v === null || v === undefined) continue;
    if (typeof v === "object") {
      if (v && "deg" in v) parts.push(`${k} ${(+v.deg).toFixed(2)}°`);
      else if (k !== "limits" && k !== "state") parts.push(`${k} ${JSON.stringify(v).slice(0, 60)}`);
    } else parts.push(`${k} ${typeof v === "number" && !Number.isInteger(v) ? v.toFixed(3) : v}`);
  }
  return parts.join(", ");
}

function isProblem(ev) {
  const inner = ev.event && typeof ev.event === "object" ? ev.event : {};
  return PROBLEMS.has(ev.type) || !!ev.error || ev.connected === false || inner.state === "failed" || !!inner.error;
}

export function addEvent(ev) {
  // state events are the steady heartbeat of the stream; log only the interesting ones
  if (ev.type === "state" && !ev.error && ev.connected !== false) return;
  ev = Object.assign({ time: new Date().toISOString() }, ev);
  if (ev.type === "link_down" || ev.type === "link_up") {
    const c = links.get(ev.head) || { down: 0, up: 0 };
    c[ev.type === "link_down" ? "down" : "up"] += 1;
    links.set(ev.head, c);
  }
  log.unshift(ev);
  if (log.length > MAX_EVENTS) log.pop();
  if (state.tab === "diagnostics") renderEvents();
}

function renderEvents() {
  const tbody = $("events").querySelector("tbody");
  const problemsOnly = $("events-problems").checked;
  tbody.replaceChildren();
  for (const ev of log) {
    if (problemsOnly && !isProblem(ev)) continue;
    tbody.append(h("tr", { class: isProblem(ev) ? "problem" : NOTICES.has(ev.type) ? "notice" : "" },
      h("td", {}, clock(ev.time)),
      h("td", {}, ev.head || ""),
      h("td", {}, ev.type),
      h("td", {}, describe(ev))));
  }
  if (!tbody.children.length) tbody.append(h("tr", {}, h("td", { colspan: 4, class: "hint" }, "no events yet")));
  const parts = [...links.entries()].map(([id, c]) => `${id}: ${c.down} down / ${c.up} up`);
  const head = selectedHead();
  if (head && head.health && Number.isFinite(head.health.reconnects)) parts.unshift(`${head.id} reconnects ${head.health.reconnects}`);
  else if (head && Number.isFinite(head.reconnects)) parts.unshift(`${head.id} reconnects ${head.reconnects}`);
  $("link-counts").textContent = parts.join(" · ");
}

function seconds(t) { return typeof t === "number" ? t : Date.parse(t) / 1000; }

function clock(t) {
  const d = new Date(seconds(t) * 1000);
  if (isNaN(d)) return String(t);
  const p = (n, w = 2) => String(n).padStart(w, "0");
  return `${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}.${p(d.getMilliseconds(), 3)}`;
}

/** Join consecutive reads/writes in one direction less than 25 ms apart (a unit's reply arrives in pieces). */
function coalesce(frames) {
  const out = [];
  for (const f of frames) {
    const last = out[out.length - 1];
    const t = seconds(f.time);
    if (last && last.dir === f.dir && t - last.end < 0.025) {
      last.hex = (last.hex + " " + (f.hex || "")).trim();
      last.end = t;
    } else out.push({ dir: f.dir, time: f.time, end: t, hex: f.hex || "", text: f.text });
  }
  return out;
}

/** Printable ASCII as itself, CR and LF as backslash escapes, other bytes as a middle dot (glyphs every font has). */
function textOf(f) {
  if (!f.hex) return f.text || "";
  return f.hex.split(/\s+/).filter(Boolean).map((b) => {
    const c = parseInt(b, 16);
    if (c === 13) return "\\r";
    if (c === 10) return "\\n";
    return c >= 32 && c < 127 ? String.fromCharCode(c) : "·";
  }).join("");
}

async function loadFrames() {
  const head = selectedHead();
  if (!head || state.tab !== "diagnostics" || !$("frames-live").checked) return;
  let frames;
  try {
    frames = await api(`/heads/${encodeURIComponent(head.id)}/frames?n=100`);
    framesError = false;
  } catch (e) {
    if (!framesError) showError(e, "serial frames");
    framesError = true;
    return;
  }
  if (!Array.isArray(frames)) frames = frames.frames || [];
  const tbody = $("frames").querySelector("tbody");
  tbody.replaceChildren();
  // newest first, one row per message rather than per read()
  for (const f of coalesce(frames).reverse()) {
    const dir = (f.dir || "").toLowerCase();
    tbody.append(h("tr", { class: "dir-" + dir },
      h("td", {}, clock(f.time)),
      h("td", { class: "dir-" + dir }, dir === "tx" ? "→ tx" : dir === "rx" ? "← rx" : dir),
      h("td", { class: "hex dir-" + dir }, f.hex || ""),
      h("td", { class: "dir-" + dir }, textOf(f))));
  }
  if (!frames.length) tbody.append(h("tr", {}, h("td", { colspan: 4, class: "hint" }, "no frames yet")));
}

export function init() {
  $("events-problems").addEventListener("change", renderEvents);
  bus.on("event", addEvent);
  bus.on("tab", (tab) => {
    clearInterval(framesTimer);
    if (tab === "diagnostics") {
      renderEvents();
      loadFrames();
      framesTimer = setInterval(loadFrames, 1000);
    }
  });
  bus.on("select", () => { if (state.tab === "diagnostics") loadFrames(); });
}
