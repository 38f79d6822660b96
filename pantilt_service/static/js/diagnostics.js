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

function isProblem(ev) { return PROBLEMS.has(ev.type) || !!ev.error || ev.connected === false; }

export function addEvent(ev) {
  // state events are the steady heartbeat of the stream; log only the interesting ones
  if (ev.type === "state" && !ev.error && ev.connected !== false) return;
  if (ev.type === "calibration" && ev.event && ev.event.type === "station") return;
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
      h("td", {}, new Date(ev.time).toLocaleTimeString()),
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
  // newest first
  for (const f of frames.slice().reverse()) {
    const dir = (f.dir || "").toLowerCase();
    const t = typeof f.time === "number" ? new Date(f.time * 1000) : new Date(f.time);
    tbody.append(h("tr", { class: "dir-" + dir },
      h("td", {}, isNaN(t) ? String(f.time) : t.toLocaleTimeString() + "." + String(t.getMilliseconds()).padStart(3, "0")),
      h("td", { class: "dir-" + dir }, dir === "tx" ? "→ tx" : dir === "rx" ? "← rx" : dir),
      h("td", { class: "hex dir-" + dir }, f.hex || ""),
      h("td", { class: "dir-" + dir }, f.text || "")));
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
