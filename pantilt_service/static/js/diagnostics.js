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

// an event as one line in the operator's words: what happened and where the head was, in degrees
const MOVE_KIND = { absolute: "moving to", relative: "moving by", preset: "going to preset", home: "going home",
  point: "pointing to", center: "centring on" };
const STOP_REASON = { arrived: "arrived at", halt: "stopped by HALT at", superseded: "replaced by a newer move at",
  deadman: "stopped (the keep-alives ended) at", limit: "stopped at a limit,", stopped: "stopped at", stop: "stopped at" };

function where(head, pair) {
  if (!Array.isArray(pair) || !Number.isFinite(pair[0])) return "";
  const r = head && head.limits && head.limits.resolution_deg;
  if (r && r.pan && r.tilt) return `pan ${(pair[0] * r.pan).toFixed(2)}°, tilt ${(pair[1] * r.tilt).toFixed(2)}° (${pair[0]}, ${pair[1]} steps)`;
  return `pan ${pair[0]}, tilt ${pair[1]} steps`;
}

function runLine(ev) {
  const e = ev.event;
  if (typeof e === "string") return `${e} ${ev.calibration || ""}`.trim();
  if (!e || typeof e !== "object") return `run ${ev.run || ""}`.trim();
  const what = { station: `station ${e.index} done`, skipped: `station ${e.index} rejected${e.reason ? " (" + e.reason + ")" : ""}`,
    started: "started", solving: "solving", finished: `finished: ${e.state || "done"}`, failed: "failed" }[e.type] || e.type;
  const bits = [`run ${ev.run || e.run || ""}`.trim() + ":", what,
    Number.isFinite(e.progress) && e.type !== "finished" ? `(${Math.round(e.progress * 100)} %)` : null,
    e.calibration ? `calibration ${e.calibration}` : null, e.error || null];
  return bits.filter(Boolean).join(" ");
}

const PLAIN_SKIP = new Set(["type", "head", "time", "event_id", "replayed", "state", "limits"]);

export function describe(ev) {
  const head = state.heads.get(ev.head);
  switch (ev.type) {
    case "calibration": return runLine(ev);
    case "move_started":
      if (ev.kind === "velocity") return "jogging" + (Array.isArray(ev.velocity_steps_s) ? ` at ${ev.velocity_steps_s.map((v) => Math.round(v)).join(", ")} steps/s` : "");
      return `${MOVE_KIND[ev.kind] || (ev.kind || "move") + " to"} ${where(head, ev.target_steps)}`.trim();
    case "move_completed":
    case "move_aborted": {
      const verb = STOP_REASON[ev.reason] || (ev.type === "move_aborted" ? `stopped (${ev.reason || "aborted"})` : "done at");
      return `${verb} ${where(head, ev.position_steps)}`.trim();
    }
    case "link_up": return "link up: the unit answers";
    case "link_down": return `link down${ev.error || ev.detail ? ": " + (ev.error || ev.detail) : ""}`;
    case "schedules": return `schedules saved (${ev.count ?? "?"})${ev.who ? " by " + ev.who : ""}`;
    case "state": return ev.error ? `error: ${ev.error}` : ev.connected === false ? "unit not answering" : "state";
    default: break;
  }
  // anything else: its fields as "name value", never a dump of nested objects or ids
  const parts = [];
  for (const [k, v] of Object.entries(ev)) {
    if (PLAIN_SKIP.has(k) || v === null || v === undefined || v === "") continue;
    const name = k.replace(/_/g, " ");
    if (typeof v === "object") { if (v && "deg" in v) parts.push(`${name} ${(+v.deg).toFixed(2)}°`); }
    else parts.push(`${name} ${typeof v === "number" && !Number.isInteger(v) ? v.toFixed(3) : v}`);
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
