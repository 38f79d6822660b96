// Verification: the selected head's verifications over time (median pointing error against the
// threshold), the drift verdicts, and its schedules (edit, run now). Lives in the Calibration view.

import { api, attempt, toast } from "./api.js";
import { state, bus, $, h, applyRole, may, selectedHead } from "./state.js";
import * as svg from "./svg.js";

const enc = encodeURIComponent;
let verifications = [];
let schedules = [];
let editing = null;       // index of the schedule in the form, or -1 for a new one, null when closed
let highlighted = null;   // run id of a verification picked from the history
let reloadTimer = null;

const RELOAD_ON = new Set(["verification", "schedule", "schedules", "recalibration", "drift"]);

// -- layout ----------------------------------------------------------------------------------

function build() {
  const card = $("verify-card");
  const stations = h("select", { id: "verify-stations", title: "stations of the verification (5 to 9)" },
    ...[5, 6, 7, 8, 9].map((n) => h("option", { value: n, selected: n === 7 }, `${n} stations`)));
  card.replaceChildren(
    h("div", { class: "card-head" },
      h("h3", {}, "Verification ", h("span", { class: "pill", id: "verify-verdict" }, "—")),
      h("div", { class: "verify-tools" }, stations,
        h("label", { class: "inline", title: "also check the step maps from the rotation between views of the scene (the first such run takes the baseline)" },
          h("input", { type: "checkbox", id: "verify-board-free" }), "board-free"),
        h("button", { id: "verify-now", dataset: { role: "admin" }, "aria-describedby": "verify-message", onclick: verifyNow }, "Verify now"))),
    h("p", { class: "hint", id: "verify-message" }),
    h("div", { class: "verify-grid" },
      h("figure", {}, h("figcaption", {}, "Median pointing error of each verification (px); dashed: the drift threshold"),
        svgEl("verify-plot", "0 0 640 230")),
      h("div", { class: "verify-list" }, h("h4", {}, "Drift verdicts"),
        h("table", { class: "table", id: "verify-table" },
          h("thead", {}, h("tr", {}, ...["time", "run", "calibration", "verdict", "median px", "drift"].map((t) => h("th", {}, t)))),
          h("tbody")))),
    h("h4", { class: "verify-sub" }, "Schedules ", h("span", { class: "muted", id: "schedule-source" })),
    h("table", { class: "table", id: "schedule-table" },
      h("thead", {}, h("tr", {}, ...["#", "kind", "when", "stations", "on drift", "threshold", "status", "next", ""].map((t) => h("th", {}, t)))),
      h("tbody")),
    scheduleForm());
}

function svgEl(id, viewBox) {
  const e = svg.el("svg", { id, viewBox });
  return e;
}

function scheduleForm() {
  const sel = (id, options, onchange) => h("select", { id, onchange }, ...options.map(([v, t]) => h("option", { value: v }, t)));
  return h("form", { id: "schedule-form", class: "schedule-form", hidden: true, onsubmit: saveSchedule },
    h("label", {}, "kind", sel("sf-kind", [["verify", "verify"], ["calibrate", "calibrate"]], stationBounds)),
    h("label", {}, "when", sel("sf-trigger", [["every", "every"], ["cron", "cron (m h dom mon dow)"], ["after", "after a reset"]], checkInterval)),
    h("label", {}, "value", h("input", { id: "sf-value", placeholder: "6h  ·  0 3 * * *", size: 14, oninput: checkInterval,
      title: `an interval of ${MIN_EVERY_TEXT} or more ("30m", "6h", "1d"), or a cron line` })),
    h("label", {}, "stations", h("input", { id: "sf-stations", type: "number", min: 5, max: 9, placeholder: "7" })),
    h("label", {}, "on drift", sel("sf-on-drift", [["notify", "notify"], ["recalibrate", "recalibrate"]])),
    h("label", {}, "threshold px", h("input", { id: "sf-drift", type: "number", step: "any", min: 0.01, value: 1 })),
    h("label", {}, "quiet", h("input", { id: "sf-quiet", placeholder: "5m", size: 5 })),
    h("div", { class: "row end" },
      h("button", { type: "button", class: "ghost small", onclick: closeForm }, "Cancel"),
      h("button", { type: "submit", class: "small", id: "sf-save", dataset: { role: "admin" } }, "Save")));
}

// -- what the service accepts (schedules.py), so the form offers nothing it would refuse ----------

const STATIONS = { verify: [5, 9], calibrate: [9, 400] };   // schedules.py VERIFY_STATIONS, a calibrate schedule's
const MIN_EVERY_S = 300;                                     // the shortest interval the service runs
const MIN_EVERY_TEXT = "5 minutes";
const UNIT_S = { s: 1, m: 60, h: 3600, d: 86400 };

/** Seconds in "90m", "1h30m", "45s" (schedules.parse_duration), or NaN. */
export function durationSeconds(text) {
  const s = String(text || "").trim().toLowerCase();
  const re = /([0-9]+(?:\.[0-9]+)?)\s*([smhd])\s*/gy;
  let total = 0, m, pos = 0;
  while ((m = re.exec(s))) { total += parseFloat(m[1]) * UNIT_S[m[2]]; pos = re.lastIndex; }
  return pos > 0 && pos === s.length ? total : NaN;
}

function stationBounds() {
  const [lo, hi] = STATIONS[$("sf-kind").value] || STATIONS.verify;
  const input = $("sf-stations");
  input.min = lo; input.max = hi;
  input.title = `${lo} to ${hi} stations for a ${$("sf-kind").value} schedule`;
}

function checkInterval() {
  const input = $("sf-value");
  let why = "";
  if ($("sf-trigger").value === "every") {
    const secs = durationSeconds(input.value);
    if (!input.value.trim()) why = "Give an interval such as 30m, 6h or 1d.";
    else if (!Number.isFinite(secs)) why = `"${input.value.trim()}" is not an interval: numbers with s, m, h or d, such as 30m, 6h or 1h30m.`;
    else if (secs < MIN_EVERY_S) why = `Every ${input.value.trim()} is too often: schedules run at most every ${MIN_EVERY_TEXT}.`;
  }
  input.setCustomValidity(why);
  return why;
}

// -- loading -----------------------------------------------------------------------------------

async function load() {
  const head = selectedHead();
  if (!head || state.fleet) return;   // verifications and schedules stay on the hosts
  const id = head.id;
  try {
    const [v, s] = await Promise.all([api(`/heads/${enc(id)}/verifications?limit=200`), api(`/heads/${enc(id)}/schedules`)]);
    if (!selectedHead() || selectedHead().id !== id) return;
    verifications = Array.isArray(v) ? v : [];
    schedules = Array.isArray(s) ? s : [];
  } catch (e) {
    verifications = []; schedules = [];
    if (e.status !== 404) $("verify-message").textContent = e.detail || String(e);
  }
  render();
}

function reloadSoon() {
  clearTimeout(reloadTimer);
  reloadTimer = setTimeout(load, 300);
}

// -- rendering ---------------------------------------------------------------------------------

function threshold() {
  const s = schedules.find((x) => (x.kind || "verify") === "verify" && Number.isFinite(x.drift_px));
  if (s) return s.drift_px;
  const v = verifications.find((x) => Number.isFinite(x.drift_px));
  return v ? v.drift_px : 1.0;
}

function render() {
  const head = selectedHead();
  const last = head && head.verification;
  const pill = $("verify-verdict");
  pill.textContent = last ? `${last.verdict}${Number.isFinite(last.median_px) ? ` · ${last.median_px.toFixed(2)} px` : ""}` : "not verified";
  pill.className = "pill " + (last ? (last.verdict === "drifted" ? "warn" : "ok") : "");
  $("verify-message").textContent = last ? last.message || "" : head && head.calibration
    ? "The active calibration has not been verified yet." : "Verification needs an active calibration.";
  plot();
  renderVerdicts();
  renderSchedules();
  // nothing to verify without an active calibration: disabled, and the message beside it says why
  const now = $("verify-now");
  const can = !!(head && head.calibration);
  now.dataset.busy = can ? "0" : "1";
  now.dataset.title = can ? "check the active calibration at a few stations (no fit)" : "needs an active calibration: run or activate one first";
  applyRole($("verify-card"));
  if (!can && may("admin")) now.title = now.dataset.title;
}

function timeUnit(spanMs) {
  if (spanMs < 120e3) return [1e3, "seconds ago"];
  if (spanMs < 2 * 3600e3) return [60e3, "minutes ago"];
  if (spanMs < 3 * 86400e3) return [3600e3, "hours ago"];
  return [86400e3, "days ago"];
}

function plot() {
  const el = $("verify-plot");
  const pts = verifications.filter((v) => Number.isFinite(v.median_px) && v.time).map((v) => ({ ...v, t: Date.parse(v.time) }));
  if (!pts.length) return svg.noData(el, "no verifications yet");
  svg.clear(el);
  const now = Date.now();
  const [unit, label] = timeUnit(now - Math.min(...pts.map((p) => p.t)));
  const ago = (t) => (now - t) / unit;
  const thr = threshold();
  const oldest = Math.max(...pts.map((p) => ago(p.t)));
  const top = Math.max(thr * 1.3, ...pts.map((p) => p.median_px * 1.1));
  const a = svg.axes(el, { xDomain: [oldest * 1.05 + 1e-3, 0], yDomain: [0, top], xLabel: label, yLabel: "median px" });
  const [L, , R] = a.plot;
  svg.el("line", { x1: L, x2: R, y1: a.y(thr), y2: a.y(thr), class: "threshold" }, el);
  svg.el("text", { x: R - 4, y: a.y(thr) - 5, "text-anchor": "end", class: "label", text: `threshold ${svg.fmt(thr, 3)} px` }, el);
  const sorted = pts.slice().sort((p, q) => p.t - q.t);
  svg.el("polyline", { points: sorted.map((p) => `${a.x(ago(p.t))},${a.y(p.median_px)}`).join(" "), class: "trend" }, el);
  const g = svg.el("g", { class: "verifications" }, el);
  for (const p of sorted) {
    const c = svg.el("circle", { cx: a.x(ago(p.t)), cy: a.y(p.median_px), r: p.run === highlighted ? 5 : 3.5,
      class: "verif " + (p.verdict === "drifted" ? "drifted" : "ok"), "data-run": p.run }, g);
    svg.el("title", { text: `${p.run} · ${new Date(p.t).toLocaleString()} · ${p.verdict} · median ${p.median_px.toFixed(3)} px (${p.calibration})` }, c);
  }
}

function driftText(v) {
  const d = v.drift;
  if (!d) return v.board_free && v.board_free.change ? boardFreeText(v.board_free) : "—";
  const parts = [];
  if (Math.abs(d.pan_scale_rel) >= 2e-4) parts.push(`pan scale ${(d.pan_scale_rel * 100).toFixed(2)} %`);
  if (Math.abs(d.tilt_scale_rel) >= 2e-4) parts.push(`tilt scale ${(d.tilt_scale_rel * 100).toFixed(2)} %`);
  if (Math.abs(d.pan_offset_deg) >= 0.01) parts.push(`pan ${d.pan_offset_deg.toFixed(3)}°`);
  if (Math.abs(d.tilt_offset_deg) >= 0.01) parts.push(`tilt ${d.tilt_offset_deg.toFixed(3)}°`);
  let out = parts.join(", ") || "within noise";
  if (v.board_free && v.board_free.verdict) out += ` · board-free: ${v.board_free.verdict}`;
  return out;
}

function boardFreeText(bf) {
  const c = bf.change || {};
  return `board-free: pan scale ${((c.pan_scale_rel || 0) * 100).toFixed(2)} %, tilt scale ${((c.tilt_scale_rel || 0) * 100).toFixed(2)} %`;
}

function renderVerdicts() {
  const tbody = $("verify-table").querySelector("tbody");
  tbody.replaceChildren();
  if (!verifications.length) {
    tbody.append(h("tr", {}, h("td", { colspan: 6, class: "hint" }, "none yet")));
    return;
  }
  for (const v of verifications.slice(0, 12)) {
    tbody.append(h("tr", { class: (v.verdict === "drifted" ? "notice" : "") + (v.run === highlighted ? " active" : ""), dataset: { run: v.run } },
      h("td", {}, v.time ? new Date(v.time).toLocaleString() : "—"),
      h("td", {}, v.run),
      h("td", {}, v.calibration || "—"),
      h("td", {}, h("span", { class: "pill " + (v.verdict === "drifted" ? "warn" : "ok"), title: v.message || "" }, v.verdict || "?")),
      h("td", { class: "num" }, Number.isFinite(v.median_px) ? v.median_px.toFixed(3) : "—"),
      h("td", { class: "drift", title: v.message || "" }, driftText(v))));
  }
}

function whenText(s) {
  const parts = [];
  if (s.every) parts.push(`every ${s.every}`);
  if (s.cron) parts.push(`cron ${s.cron}`);
  if (s.after) parts.push(`after a ${s.after}`);
  return parts.join(" and ");
}

function renderSchedules() {
  const tbody = $("schedule-table").querySelector("tbody");
  tbody.replaceChildren();
  const src = schedules.length && schedules[0].status ? schedules[0].status.source : null;
  $("schedule-source").textContent = src === "config" ? "(from the configuration)" : src === "stored" ? "(set here)" : "";
  for (const s of schedules) {
    const st = s.status || {};
    const stateClass = { waiting: "warn", running: "running", failed: "bad", idle: "" }[st.state] || "";
    tbody.append(h("tr", { dataset: { index: s.index } },
      h("td", {}, String(s.index)),
      h("td", {}, s.kind || "verify"),
      h("td", {}, whenText(s)),
      h("td", { class: "num" }, s.stations ?? "—"),
      h("td", {}, (s.kind || "verify") === "verify" ? s.on_drift || "notify" : "—"),
      h("td", { class: "num" }, Number.isFinite(s.drift_px) ? `${s.drift_px} px` : "—"),
      h("td", { class: "status" }, h("span", { class: "pill " + stateClass }, st.state || "idle"),
        st.message ? h("span", { class: "muted" }, " " + st.message) : null),
      h("td", {}, st.next_due ? new Date(st.next_due).toLocaleString() : st.pending ? "now" : "—"),
      h("td", { class: "actions" },
        h("button", { class: "small", dataset: { role: "admin" }, "aria-label": `run schedule ${s.index} now`, onclick: () => runNow(s.index) }, "Run now"),
        h("button", { class: "small secondary", dataset: { role: "admin" }, "aria-label": `edit schedule ${s.index}`, onclick: () => openForm(s.index) }, "Edit"),
        h("button", { class: "small ghost", dataset: { role: "admin" }, "aria-label": `remove schedule ${s.index}`, onclick: () => removeSchedule(s.index) }, "Remove"))));
  }
  tbody.append(h("tr", {}, h("td", { colspan: 9 },
    schedules.length ? null : h("span", { class: "hint" }, "no schedules "),
    h("button", { class: "small secondary", id: "schedule-add", dataset: { role: "admin" }, onclick: () => openForm(-1) }, "Add schedule"))));
}

// -- actions -----------------------------------------------------------------------------------

async function verifyNow() {
  const head = selectedHead();
  if (!head) return;
  const body = { kind: "verify", stations: parseInt($("verify-stations").value, 10) };
  if ($("verify-board-free").checked) body.board_free = true;
  const r = await attempt("verify", () => api(`/heads/${enc(head.id)}/calibrations`, { method: "POST", body }));
  if (r && r.id) toast(`verification ${r.id} started`);
}

async function runNow(index) {
  const head = selectedHead();
  const r = await attempt("run now", () => api(`/heads/${enc(head.id)}/schedules/${index}/run`, { method: "POST" }));
  if (r && r.id) { toast(`schedule ${index}: run ${r.id} started`); reloadSoon(); }
}

function plain(s) {
  const out = {};
  for (const [k, v] of Object.entries(s)) if (k !== "index" && k !== "status") out[k] = v;
  return out;
}

async function putSchedules(list) {
  const head = selectedHead();
  const r = await attempt("schedules", () => api(`/heads/${enc(head.id)}/schedules`, { method: "PUT", body: list }));
  if (Array.isArray(r)) { schedules = r; render(); return true; }
  return false;
}

function openForm(index) {
  editing = index;
  const s = index >= 0 ? schedules[index] : { kind: "verify", every: "6h", stations: 7, on_drift: "notify", drift_px: 1.0 };
  $("sf-kind").value = s.kind || "verify";
  $("sf-trigger").value = s.every ? "every" : s.cron ? "cron" : "after";
  $("sf-value").value = s.every || s.cron || "";
  $("sf-stations").value = s.stations ?? "";
  $("sf-on-drift").value = s.on_drift || "notify";
  $("sf-drift").value = s.drift_px ?? 1;
  $("sf-quiet").value = s.quiet || "";
  stationBounds();
  checkInterval();
  $("schedule-form").hidden = false;
  $("sf-save").textContent = index >= 0 ? `Save schedule ${index}` : "Add";
  applyRole($("schedule-form"));
}

function closeForm() { editing = null; $("schedule-form").hidden = true; }

async function saveSchedule(e) {
  e.preventDefault();
  if (editing === null) return;
  if (checkInterval() || !e.target.checkValidity()) { e.target.reportValidity(); return; }
  const old = editing >= 0 ? plain(schedules[editing]) : {};
  const s = {};
  for (const k of ["pan_range_deg", "tilt_range_deg", "calibrate_stations", "board_free", "enabled"]) if (k in old) s[k] = old[k];
  s.kind = $("sf-kind").value;
  const trig = $("sf-trigger").value, value = $("sf-value").value.trim();
  if (trig === "after") s.after = "reset";
  else s[trig] = value;
  if (old.after && trig !== "after") s.after = old.after;
  const n = parseInt($("sf-stations").value, 10);
  if (Number.isFinite(n)) s.stations = n;
  if (s.kind === "verify") s.on_drift = $("sf-on-drift").value;
  const d = parseFloat($("sf-drift").value);
  if (Number.isFinite(d)) s.drift_px = d;
  if ($("sf-quiet").value.trim()) s.quiet = $("sf-quiet").value.trim();
  const list = schedules.map(plain);
  if (editing >= 0) list[editing] = s; else list.push(s);
  if (await putSchedules(list)) { toast(editing >= 0 ? `schedule ${editing} saved` : "schedule added"); closeForm(); }
}

async function removeSchedule(index) {
  const list = schedules.map(plain).filter((_, i) => i !== index);
  if (await putSchedules(list)) toast(`schedule ${index} removed`, "warn");
}

// -- wiring ------------------------------------------------------------------------------------

export function init() {
  if (!$("verify-card")) return;
  build();
  bus.on("select", () => { highlighted = null; closeForm(); load(); });
  bus.on("tab", (tab) => { if (tab === "calibration") load(); });
  let last;
  bus.on("head", (head) => {
    if (head.id !== state.selected) return;
    const key = JSON.stringify([head.calibration, head.verification]);
    if (key !== last) { last = key; render(); }
  });
  bus.on("event", (ev) => {
    if (ev.replayed || ev.head !== state.selected) return;
    if (RELOAD_ON.has(ev.type) || (ev.type === "calibration" && ev.event && ev.event.type === "finished")) reloadSoon();
  });
  // a verification picked in the history (its result is spec section 8's, not a calibration's)
  bus.on("verification-result", (res, id) => {
    highlighted = id;
    $("verify-card").scrollIntoView({ block: "nearest" });
    render();
  });
}
