// Follow a moving target (docs/tracking.md): arm "Follow", click the target in the camera image (or pick
// a marker the camera sees), and the head follows it (POST /heads/{id}/track). The track's state, and its
// error from the hold pixel and the head's rate over the last 30 s, come from GET /heads/{id}/track, read
// while it lives and at once on each `track` event; Stop is DELETE. HALT (the top bar, Esc) ends a track
// in the core like any other move: this panel only shows it end.

import { api, attempt, toast } from "./api.js";
import { state, bus, $, h, may, applyRole, selectedHead } from "./state.js";
import * as svg from "./svg.js";

const WINDOW_S = 30;
const POLL_MS = 250;
const MARKERS_MS = 1200;
const GAP_S = 2;           // an error line breaks after this long without a detection
const LIVE = new Set(["acquiring", "tracking"]);
const enc = encodeURIComponent;

let view = null;          // the selected head's current (or last) track, as GET /heads/{id}/track gives it
let samples = [];         // {t: s (page clock), err: px | null, pan, tilt: deg/s}, the last WINDOW_S
let seen = null;          // the last GET .../track/markers of the selected head
let pollTimer = null;
let markerTimer = null;
let reading = false;
// heads with a track (a `track` event seen, replayed history included): GET .../track of a head that never
// tracked is a 404, which the page does not ask for
const tracked = new Set();

function now() { return performance.now() / 1000; }
function headId() { return state.selected; }
function alive() { return !!view && LIVE.has(view.state); }

// -- layout ---------------------------------------------------------------------------------

function build() {
  $("track-card").replaceChildren(
    h("div", { class: "card-head" },
      h("h3", {}, "Follow ", h("span", { class: "muted" }, "a moving target")),
      h("span", { class: "pill", id: "track-state", role: "status", "aria-live": "polite", dataset: { state: "" } }, "no track")),
    h("div", { class: "row track-tools" },
      h("button", { id: "follow-mode", type: "button", "aria-pressed": "false", dataset: { role: "operator" },
        title: "then click the target in the camera image: the head follows it", onclick: () => arm(!state.follow) }, "Follow…"),
      h("label", { class: "inline", title: "the size of what you click, for following it by its appearance" }, "size",
        h("input", { id: "follow-size", type: "number", min: "8", max: "2000", step: "8", value: "64", class: "narrow",
          "aria-label": "size of the target (px)" }), "px"),
      h("button", { id: "track-stop", type: "button", class: "secondary", dataset: { role: "operator", busy: "1" },
        title: "stop following; the head comes to rest", onclick: stop }, "Stop")),
    h("div", { class: "track-markers", id: "track-markers", hidden: true }),
    h("dl", { class: "facts track-facts", id: "track-facts" }),
    svg.el("svg", { id: "track-plot", class: "track-plot", viewBox: "0 0 560 210", role: "img",
      "aria-label": "the track's error from the hold pixel (px) and the head's rate (°/s) over the last 30 s" }),
    h("p", { class: "hint", id: "track-hint" }));
  render();
}

function arm(on) {
  state.follow = !!on && may("operator");
  $("follow-mode").setAttribute("aria-pressed", state.follow ? "true" : "false");
  $("follow-mode").classList.toggle("armed", state.follow);
  $("camera-wrap").classList.toggle("following", state.follow);
  clearInterval(markerTimer);
  markerTimer = null;
  if (state.follow) {
    readMarkers();
    markerTimer = setInterval(readMarkers, MARKERS_MS);
  } else {
    seen = null;
  }
  render();
}

// -- the markers the camera sees ------------------------------------------------------------------

async function readMarkers() {
  const id = headId();
  if (!id || state.tab !== "operate" || document.hidden) return;
  try {
    const r = await api(`/heads/${enc(id)}/track/markers`, { timeout: 6000 });
    if (id === headId() && state.follow) seen = r;
  } catch (e) {
    if (id === headId()) seen = { markers: [], error: e.detail || e.message };
  }
  render();
}

function inside(poly, [u, v]) {
  let inn = false;
  for (let i = 0, j = poly.length - 1; i < poly.length; j = i++) {
    const [ui, vi] = poly[i], [uj, vj] = poly[j];
    if ((vi > v) !== (vj > v) && u < ((uj - ui) * (v - vi)) / (vj - vi) + ui) inn = !inn;
  }
  return inn;
}

/** The seen marker a click at pixel falls on (its outline, or a few pixels round a small one). */
function markerAt(pixel) {
  for (const m of (seen && seen.markers) || []) {
    const side = Math.hypot(m.corners[0][0] - m.corners[2][0], m.corners[0][1] - m.corners[2][1]) / Math.SQRT2;
    if (inside(m.corners, pixel) || Math.hypot(pixel[0] - m.center[0], pixel[1] - m.center[1]) < Math.max(12, side * 0.7)) return m;
  }
  return null;
}

// -- start, read, stop ----------------------------------------------------------------------------

function size() {
  const s = parseFloat($("follow-size").value);
  return Number.isFinite(s) && s > 0 ? Math.min(2000, s) : 64;
}

async function start(target, what) {
  const id = headId();
  if (!id) return;
  arm(false);
  const r = await attempt(`follow ${what}`, () => api(`/heads/${enc(id)}/track`, { method: "POST", body: { target } }));
  if (!r) {
    if (target.pixel) $("track-hint").textContent = "That region can't be followed (the toast says why): click on something " +
      "with texture, or on a marker's outline (arm Follow to see the markers the camera finds).";
    return;
  }
  tracked.add(id);
  if (id !== headId()) return;
  samples = [];
  show(r);
  toast(`${id} follows ${what}`);
  poll();
}

/** A click on the camera image while Follow is armed (camera.js hands it over). */
function onCameraClick({ head, pixel }) {
  if (head !== headId()) return;
  const m = markerAt(pixel);
  if (m) return start({ marker: m.id }, `marker ${m.id}`);
  return start({ pixel: pixel.map((x) => +x.toFixed(1)), size_px: size() }, `what is at (${pixel[0].toFixed(0)}, ${pixel[1].toFixed(0)}) px`);
}

async function stop() {
  const id = headId();
  if (!id) return;
  const r = await attempt("stop following", () => api(`/heads/${enc(id)}/track`, { method: "DELETE" }));
  if (r && id === headId()) show(r);
}

async function read() {
  const id = headId();
  if (!id || reading || state.fleet) return;   // the front forwards hosts' track events, not their tracks
  reading = true;
  try {
    const r = await api(`/heads/${enc(id)}/track`, { timeout: 3000 });
    if (id === headId()) show(r);
  } catch (e) {
    if (e.status === 404 && id === headId()) { view = null; render(); }
  } finally {
    reading = false;
  }
}

function poll() {
  clearInterval(pollTimer);
  pollTimer = setInterval(() => {
    if (!alive()) { clearInterval(pollTimer); pollTimer = null; return; }
    read();
  }, POLL_MS);
}

function show(r) {
  if (!view || view.id !== r.id) samples = [];
  const last = view && view.id === r.id ? view : null;
  view = r;
  const rate = r.rate_deg_s || { pan: 0, tilt: 0 };
  const t = now();
  // an error point per new detection (a poll between two frames adds none); the rate at every read
  const detected = LIVE.has(r.state) && Number.isFinite(r.error_px) && (!last || r.detections !== last.detections);
  samples.push({ t, err: detected ? r.error_px : null, pan: rate.pan, tilt: rate.tilt, live: LIVE.has(r.state) });
  samples = samples.filter((s) => s.t > t - WINDOW_S);
  if (alive() && !pollTimer) poll();
  render();
}

// -- drawing --------------------------------------------------------------------------------------

function render() {
  const card = $("track-card");
  if (!card || !$("track-state")) return;
  const head = selectedHead();
  const pill = $("track-state");
  const st = view ? view.state : "";
  const phase = view && (view.phase || view.lost_phase);   // a lost target's phase (hold, search), where the service gives one
  pill.textContent = view ? st + (phase ? ` · ${phase}` : "") : "no track";
  pill.dataset.state = st;
  pill.className = "pill track-" + (st || "none");
  $("track-stop").dataset.busy = alive() ? "0" : "1";
  applyRole(card);
  $("follow-mode").textContent = state.follow ? "Click the target… (again: cancel)" : "Follow…";
  renderFacts();
  renderMarkers();
  drawPlot();
  drawOverlay();
  const hint = $("track-hint");
  if (!head) hint.textContent = "";
  else if (!may("operator")) hint.textContent = "Following needs an operator token.";
  else if (state.follow) hint.textContent = "Click the target in the camera image, or a marker below. The head turns to keep it at the crosshair.";
  else if (alive()) hint.textContent = "HALT, Stop, or any other move ends the track.";
  else hint.textContent = "Arm Follow, then click what to follow in the camera image.";
}

function renderFacts() {
  const dl = $("track-facts");
  dl.replaceChildren();
  if (!view) return;
  const fact = (k, v, cls) => dl.append(h("dt", {}, k), h("dd", { class: cls }, v));
  fact("target", view.source === "marker" ? `marker ${view.marker}` : view.source === "pixel" ? "clicked region" : "external detections");
  fact("error", Number.isFinite(view.error_px) ? `${view.error_px.toFixed(1)} px` : "—");
  const r = view.rate_deg_s || {};
  fact("rate", `pan ${(r.pan || 0).toFixed(1)} · tilt ${(r.tilt || 0).toFixed(1)} °/s`);
  if (view.model) fact("geometry", view.model === "calibration" ? "active calibration" : "nominal lens (uncalibrated)", view.model === "nominal" ? "warn" : "");
  if (Number.isFinite(view.confidence)) fact("confidence", `${Math.round(100 * view.confidence)} %`, view.confidence < 0.3 ? "warn" : "");
  if (Number.isFinite(view.latency_ms)) fact("latency", `${view.latency_ms.toFixed(0)} ms`);
  fact("detections", String(view.detections ?? 0));
  if (view.reason) fact("ended", view.reason);
}

function renderMarkers() {
  const box = $("track-markers");
  const list = (seen && seen.markers) || [];
  box.hidden = !state.follow;
  if (!state.follow) { box.replaceChildren(); return; }
  if (!seen) { box.replaceChildren(h("span", { class: "hint" }, "looking for markers…")); return; }
  if (seen.error) { box.replaceChildren(h("span", { class: "hint" }, `markers: ${seen.error}`)); return; }
  box.replaceChildren(
    h("span", { class: "muted" }, list.length ? "markers seen:" : "no marker in view"),
    ...list.map((m) => h("button", { type: "button", class: "small secondary", dataset: { marker: m.id, role: "operator" },
      onclick: () => start({ marker: m.id }, `marker ${m.id}`) }, `marker ${m.id}`)));
  applyRole(box);
}

function drawOverlay() {
  const o = $("track-overlay");
  const img = $("camera");
  if (!o) return;
  svg.clear(o);
  const W = img.naturalWidth || (seen && seen.image_size && seen.image_size[0]);
  const H = img.naturalHeight || (seen && seen.image_size && seen.image_size[1]);
  if (!W || !H) return;
  o.setAttribute("viewBox", `0 0 ${W} ${H}`);
  o.setAttribute("preserveAspectRatio", "none");
  if (state.follow && seen && seen.markers) {
    for (const m of seen.markers) {
      svg.el("polygon", { points: m.corners.map((c) => c.join(",")).join(" "), class: "marker-seen" }, o);
      svg.el("text", { x: m.center[0], y: m.corners.reduce((a, c) => Math.min(a, c[1]), H) - 6, "text-anchor": "middle",
        class: "marker-id", text: `${m.id}` }, o);
    }
  }
  if (alive() && view.pixel) {
    const [u, v] = view.pixel, r = W / 30;
    svg.el("rect", { x: u - r, y: v - r, width: 2 * r, height: 2 * r, class: "track-box" }, o);
  }
}

function drawPlot() {
  const plot = $("track-plot");
  svg.clear(plot);
  const [W, H] = svg.viewSize(plot);
  const errs = samples.filter((s) => s.err !== null);
  plot.dataset.points = String(errs.length);
  const t1 = now();
  const xs = (s) => s.t - t1;
  const eMax = Math.max(10, ...errs.map((s) => s.err)) * 1.1;
  const top = svg.axes(plot, { box: [0, 0, W, H * 0.55], xDomain: [-WINDOW_S, 0], yDomain: [0, eMax], yLabel: "error px",
    margin: { l: 46, r: 10, t: 8, b: 18 }, yTicks: 3 });
  // the time axis is the lower plot's
  top.g.querySelectorAll('text[text-anchor="middle"]').forEach((t) => { if (+t.getAttribute("y") > top.plot[3]) t.remove(); });
  // the error as a line, broken where the target went unseen for a while or the track ended
  let run = [], prev = null;
  const flush = () => { if (run.length > 1) svg.el("polyline", { class: "track-err", points: run.join(" ") }, plot); run = []; };
  for (const s of samples) {
    if (!s.live || (s.err === null && prev && s.t - prev.t > GAP_S)) { flush(); prev = null; continue; }
    if (s.err === null) continue;
    run.push(`${top.x(xs(s)).toFixed(1)},${top.y(s.err).toFixed(1)}`);
    prev = s;
  }
  flush();
  for (const s of errs) svg.el("circle", { cx: top.x(xs(s)), cy: top.y(s.err), r: 1.6, class: "track-pt" }, plot);
  const rMax = Math.max(2, ...samples.map((s) => Math.max(Math.abs(s.pan), Math.abs(s.tilt)))) * 1.1;
  const low = svg.axes(plot, { box: [0, H * 0.55, W, H * 0.45], xDomain: [-WINDOW_S, 0], yDomain: [-rMax, rMax], yLabel: "°/s",
    xLabel: "seconds ago", margin: { l: 46, r: 10, t: 4, b: 30 }, yTicks: 3 });
  for (const ax of ["pan", "tilt"]) {
    if (samples.length > 1) svg.el("polyline", { class: `track-rate ${ax}`, points: samples.map((s) => `${low.x(xs(s)).toFixed(1)},${low.y(s[ax]).toFixed(1)}`).join(" ") }, plot);
  }
  svg.el("text", { x: low.plot[2] - 40, y: low.plot[1] + 11, "text-anchor": "end", class: "track-rate-label pan", text: "pan" }, plot);
  svg.el("text", { x: low.plot[2] - 6, y: low.plot[1] + 11, "text-anchor": "end", class: "track-rate-label tilt", text: "tilt" }, plot);
  if (!samples.length) svg.el("text", { x: W / 2, y: H * 0.3, "text-anchor": "middle", class: "label", text: "no track yet" }, plot);
}

// -- wiring ---------------------------------------------------------------------------------------

export function init() {
  if (!$("track-card")) return;
  build();
  bus.on("camera-click", onCameraClick);
  bus.on("select", (id) => {
    view = null; samples = []; seen = null;
    clearInterval(pollTimer); pollTimer = null;
    arm(false);
    if (tracked.has(id)) read(); else render();
  });
  bus.on("event", (ev) => {
    if (ev.type !== "track" || !ev.head) return;
    tracked.add(ev.head);
    if (ev.head === headId()) read();   // a state change (or one from before the page opened): the whole view now
  });
  bus.on("tab", () => { if (state.tab !== "operate" && state.follow) arm(false); });
  document.addEventListener("keydown", (e) => { if (e.key === "Escape" && state.follow) arm(false); });
  // the plot's window slides while nothing new comes in
  setInterval(() => { if (samples.length && state.tab === "operate" && !document.hidden) { drawPlot(); } }, 1000);
  bus.on("camera-size", drawOverlay);   // the first frame of a head, or a new image size
}
