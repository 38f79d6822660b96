// Calibration: start a run with a plan, follow it (progress, station images as they
// arrive), draw its result, list the history, activate a calibration.

import { api, attempt, events, toast, showError } from "./api.js";
import { state, bus, $, h, applyRole, selectedHead } from "./state.js";
import * as svg from "./svg.js";
import { DEG, T_base_cam, anglesFromSteps, apply, rotate, rotvecFromT } from "./geom.js";

const FINAL = new Set(["succeeded", "failed", "cancelled", "interrupted"]);
let run = null;          // {id, state, progress, stream, poll}
let history = [];
let historyActive;       // the active calibration as the history listing itself said (undefined: it didn't)
let shown = null;        // id of the result on screen

const enc = encodeURIComponent;

// -- runs ----------------------------------------------------------------------------------

function setupForm() {
  $("run-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const head = selectedHead();
    if (!head) return;
    const body = {
      pan_range_deg: [parseFloat($("run-pan-min").value), parseFloat($("run-pan-max").value)],
      tilt_range_deg: [parseFloat($("run-tilt-min").value), parseFloat($("run-tilt-max").value)],
      stations: parseInt($("run-stations").value, 10),
      activate: $("run-activate").checked,
    };
    if ($("run-intrinsics").value) body.intrinsics_from = $("run-intrinsics").value;
    const r = await attempt("calibration", () => api(`/heads/${enc(head.id)}/calibrations`, { method: "POST", body }));
    if (r && r.id) { toast(`calibration run ${r.id} started`); follow(r.id, r); }
  });
  $("run-cancel").addEventListener("click", async () => {
    if (!run) return;
    const r = await attempt("cancel", () => api(`/calibrations/${enc(run.id)}/cancel`, { method: "POST" }));
    if (r !== undefined) toast(`cancelling ${run.id}`, "warn");
  });
  $("history-refresh").addEventListener("click", loadHistory);
}

function stopFollowing() {
  if (!run) return;
  if (run.stream) run.stream.close();
  clearInterval(run.poll);
  clearInterval(run.clock);
}

/** Watch run `id`: its SSE events, plus a slow poll of its state in case events are missed. */
export function follow(id, initial = null) {
  if (state.fleet) return;   // a run lives on its host (the fleet front has no /calibrations): the re-register card follows its events
  stopFollowing();
  run = { id, state: "queued", progress: 0, stations: new Map(), since: null, ended: null };
  $("run-id").textContent = id;
  $("run-stations-grid").replaceChildren();
  $("run-message").textContent = "";
  setRunState(initial || { state: "queued", progress: 0 });
  const mine = run;
  mine.stream = events(`/calibrations/${enc(id)}/events`, (ev) => { if (run === mine) onRunEvent(ev); });
  mine.poll = setInterval(() => refreshRun(mine), 2000);
  mine.clock = setInterval(() => { if (run === mine) showTimes(); }, 1000);
  refreshRun(mine);
}

function clockText(s) {
  if (!Number.isFinite(s) || s < 0) return "—";
  s = Math.round(s);
  const m = Math.floor(s / 60), sec = s % 60;
  return m >= 60 ? `${Math.floor(m / 60)} h ${String(m % 60).padStart(2, "0")} min` : m ? `${m} min ${String(sec).padStart(2, "0")} s` : `${sec} s`;
}

/** Elapsed since the run was created, and what is left at this rate (after the first progress). */
function showTimes() {
  if (!run) return;
  const end = run.ended || Date.now();
  const elapsed = run.since ? (end - run.since) / 1000 : NaN;
  const done = FINAL.has(run.state);
  const p = run.progress;
  const left = done ? 0 : p > 0.02 && p < 1 ? elapsed * (1 - p) / p : NaN;
  $("run-elapsed").textContent = `elapsed ${clockText(elapsed)}`;
  $("run-remaining").textContent = done ? run.state : `remaining ${Number.isFinite(left) ? "about " + clockText(left) : "—"}`;
}

async function refreshRun(mine) {
  try {
    const r = await api(`/calibrations/${enc(mine.id)}`);
    if (run !== mine) return;
    setRunState(r);
  } catch (e) {
    if (e.status === 404) { stopFollowing(); $("run-message").textContent = e.detail; }
  }
}

function setRunState(r) {
  if (!run) return;
  const before = run.state;
  if (r.state) run.state = r.state;
  if (Number.isFinite(r.progress)) run.progress = Math.max(run.progress, r.progress);
  // the service's clock for the start, the page's for now: a run seen after a reload keeps its age
  if (r.created && !run.since) run.since = Date.parse(r.created) || null;
  if (!run.since) run.since = Date.now();
  if (FINAL.has(run.state) && !run.ended) run.ended = (r.finished && Date.parse(r.finished)) || Date.now();
  const pill = $("run-state");
  pill.textContent = run.state;
  pill.className = "pill " + run.state;
  $("run-bar").style.width = `${(run.progress * 100).toFixed(1)}%`;
  $("run-pct").textContent = `${Math.round(run.progress * 100)} %`;
  showTimes();
  const done = FINAL.has(run.state);
  $("run-cancel").dataset.busy = done ? "1" : "0";
  $("run-start").dataset.busy = done ? "0" : "1";   // one run at a time per head
  applyRole($("run-cancel").parentElement);
  applyRole($("run-form"));
  if (r.error) $("run-message").textContent = r.error;
  if (done && !run.finished) {
    run.finished = true;
    stopFollowing();
    if (run.state === "succeeded") {
      $("run-message").textContent = "finished";
      if (r.result) showResult(r.result, r.calibration || run.id);
      else refreshRun(run);
    } else if (before !== run.state) {
      toast(`run ${run.id} ${run.state}${r.error ? ": " + r.error : ""}`, run.state === "cancelled" ? "warn" : "error");
    }
    loadHistory();
    bus.emit("refresh-head");
  } else if (done && r.result && shown !== (r.calibration || run.id)) {
    showResult(r.result, r.calibration || run.id);
  }
}

function onRunEvent(ev) {
  if (ev.event && typeof ev.event === "object") ev = ev.event;   // the global stream's wrapping
  if (Number.isFinite(ev.progress)) setRunState({ progress: ev.progress, state: run.state === "queued" ? "running" : run.state });
  if (ev.type === "station" || ev.type === "skipped") addStation(ev);
  else if (ev.type === "solving") $("run-message").textContent = "solving…";
  else if (ev.type === "started") setRunState({ state: "running" });
  else if (ev.type === "finished") setRunState(ev);
  else if (ev.type === "done") refreshRun(run);
  else if (ev.type === "failed") { $("run-message").textContent = ev.error || ev.message || "failed"; refreshRun(run); }
  else if (ev.state) setRunState(ev);
}

function addStation(ev) {
  const key = String(ev.index);
  if (run.stations.has(key)) return;
  // rejected (too few corners seen): shown with its image, so the operator sees why
  const rejected = ev.type === "skipped" || ev.rejected === true;
  const img = h("img", { alt: `station ${ev.index}` });
  const card = h("div", { class: "station" + (rejected ? " rejected" : ""), dataset: { index: key },
    title: rejected ? `station ${ev.index} rejected: ${ev.reason || "too few corners"}` : `station ${ev.index}` },
    img,
    rejected ? h("span", { class: "badge" }, "rejected") : null,
    h("div", { class: "cap" }, h("span", {}, `#${ev.index}`),
      h("span", { class: "reason" }, h("b", {}, ev.corners ?? "?"), " corners")));
  run.stations.set(key, card);
  $("run-stations-grid").append(card);
  if (ev.image_url) {
    api(ev.image_url.replace(/^\/api\/v1/, ""), { blob: true })
      .then((b) => { img.src = URL.createObjectURL(b); })
      .catch(() => { img.alt = "no image"; });
  } else {
    img.alt = "no image";
  }
}

// -- history -------------------------------------------------------------------------------

export async function loadHistory() {
  const head = selectedHead();
  if (!head || state.fleet) return;   // runs and results stay on the hosts
  try {
    const r = await api(`/heads/${enc(head.id)}/calibrations`);
    if (Array.isArray(r)) { history = r; historyActive = undefined; }
    else {
      historyActive = r.active ?? null;
      // {active, calibrations: [...], runs: [...]}: one table, newest first
      const runs = (r.runs || []).map((x) => Object.assign({ kind: "run" }, x));
      const cals = (r.calibrations || []).map((x) => Object.assign({ kind: "calibration" }, x, { active: x.active || x.id === r.active }));
      history = runs.concat(cals).sort((a, b) => String(b.created || "").localeCompare(String(a.created || "")));
    }
  } catch (e) {
    history = []; historyActive = undefined;
    if (e.status !== 404) showError(e, "history");
  }
  renderHistory();
  renderIntrinsicsChoice();
}

// the run form's choice: estimate K and distortion from the run's views, or keep a stored calibration's
function renderIntrinsicsChoice() {
  const select = $("run-intrinsics");
  const keep = select.value;
  const head = selectedHead();
  const active = head && head.calibration;
  const cals = history.filter((x) => kindOf(x) === "calibration");
  select.replaceChildren(h("option", { value: "" }, "estimate from this run's views"),
    ...cals.map((c) => h("option", { value: c.id },
      `keep from ${c.id}${c.id === active || c.active ? " (active)" : ""}` +
      `${Number.isFinite(c.rms_px) ? ` · ${c.rms_px.toFixed(3)} px` : ""}` +
      `${c.created ? " · " + new Date(c.created).toLocaleDateString() : ""}`)));
  select.value = cals.some((c) => c.id === keep) ? keep : "";
}

function kindOf(item) { return item.kind || (String(item.id).startsWith("r-") ? "run" : "calibration"); }
function calibrationIdOf(item) {
  if (kindOf(item) !== "run") return item.id;
  return item.calibration || item.calibration_id || item.result_id || null;
}

function renderHistory() {
  const tbody = $("history").querySelector("tbody");
  tbody.replaceChildren();
  const head = selectedHead();
  // the listing's own word on which one is active: the head's state here may not have caught up yet
  // (a run that activates its result: the history and the head are re-read at the same time)
  const active = historyActive !== undefined ? historyActive : head && head.calibration;
  if (!history.length) tbody.append(h("tr", {}, h("td", { colspan: 6, class: "hint" }, "no runs or calibrations yet")));
  for (const item of history) {
    const kind = kindOf(item);
    const cid = calibrationIdOf(item);
    const res = item.result || {};
    const rms = item.rms_px ?? res.rms_px;
    const isActive = kind !== "run" && !!active && (cid === active || item.active === true);
    const created = item.created || item.started || res.created || "";
    const tr = h("tr", { class: isActive ? "active" : "", dataset: { id: item.id } },
      h("td", {}, item.id, isActive ? h("span", { class: "pill ok", style: "margin-left:6px" }, "active") : null),
      h("td", {}, kind),
      h("td", {}, item.state ? h("span", { class: "pill " + item.state }, item.state) : item.source || "stored",
        kind === "run" && cid ? h("span", { class: "muted" }, ` → ${cid}${cid === active ? " (active)" : ""}`) : null),
      h("td", {}, created ? new Date(created).toLocaleString() : "—"),
      h("td", { class: "num" }, Number.isFinite(rms) ? rms.toFixed(3) : "—"),
      h("td", { class: "actions" },
        h("button", { class: "small secondary", "aria-label": `view ${item.id}`, onclick: () => view(item) }, "View"),
        cid && cid !== active ? h("button", { class: "small", dataset: { role: "admin" }, "aria-label": `activate ${cid}`, onclick: () => activate(cid) }, "Activate") : null,
        kind === "run" && !FINAL.has(item.state) && (!run || run.id !== item.id)
          ? h("button", { class: "small ghost", onclick: () => follow(item.id, item) }, "Follow") : null));
    tbody.append(tr);
  }
  applyRole(tbody);
}

async function view(item) {
  if (item.result && item.result.K) return showResult(item.result, item.id);
  const head = selectedHead();
  try {
    if (kindOf(item) === "run") {
      const r = await api(`/calibrations/${enc(item.id)}`);
      if (r.result) return showResult(r.result, item.id);
      toast(`run ${item.id} has no result (${r.state}${r.error ? ": " + r.error : ""})`, "warn");
      return;
    }
    // a stored calibration: the head's own listing, else the active one when it is this
    let cal = null;
    for (const path of [`/heads/${enc(head.id)}/calibrations/${enc(item.id)}`, `/calibrations/${enc(item.id)}`]) {
      try { cal = await api(path); break; } catch (_) { cal = null; }
    }
    if (!cal && head.calibration === item.id) cal = await api(`/heads/${enc(head.id)}/calibration`);
    if (cal) showResult(cal.result || cal, item.id);
    else toast(`calibration ${item.id} cannot be shown`, "warn");
  } catch (e) { showError(e, "view"); }
}

async function activate(cid) {
  const head = selectedHead();
  if (!head) return;
  const r = await attempt("activate", () => api(`/heads/${enc(head.id)}/calibration`, { method: "PUT", body: { id: cid } }));
  if (r !== undefined) {
    toast(`${cid} is now the active calibration of ${head.id}`);
    if (r && r.result) showResult(r.result, cid);
    bus.emit("refresh-head");
    setTimeout(loadHistory, 300);
  }
}

// -- result --------------------------------------------------------------------------------

export function showResult(res, id) {
  if (res && res.kind === "verify") { bus.emit("verification-result", res, id); return; }   // js/verification.js
  shown = id;
  $("result-id").textContent = id || res.id || "";
  $("result-empty").hidden = true;
  $("result-body").hidden = false;
  const check = res.model_check;
  const pill = $("result-check");
  if (check) {
    pill.textContent = check.ok ? `model check ok (${(+check.rms_px).toFixed(3)} px)` : `model check: ${check.message || "failed"}`;
    pill.className = "pill " + (check.ok ? "ok" : "bad");
  } else { pill.textContent = `rms ${Number.isFinite(res.rms_px) ? res.rms_px.toFixed(3) : "?"} px`; pill.className = "pill"; }
  plotStations(res);
  plotResiduals(res);
  plotFit($("plot-fit-pan"), res, "pan");
  plotFit($("plot-fit-tilt"), res, "tilt");
  plotFrames(res);
  fillTable(res);
  $("result-card").dataset.shown = id || "";
}

function plotStations(res) {
  const sd = res.stations_detail || [];
  svg.barChart($("plot-stations"), sd.map((s) => String(s.index)), sd.map((s) => s.rms_px),
    { yLabel: "rms (px)", classes: sd.map((s) => (s.used === false ? "unused" : "")), refLine: Number.isFinite(res.rms_px) ? res.rms_px : null });
}

function plotResiduals(res) {
  const r = res.residuals || {};
  const errs = r.errors || [];
  svg.scatter($("plot-scatter"), errs.map((e) => e[0]), errs.map((e) => e[1]),
    { xLabel: "du (px)", yLabel: "dv (px)", ring: Number.isFinite(res.rms_px) ? res.rms_px : null });

  // vectors over the image, magnified so sub-pixel residuals are visible
  const plot = $("plot-vectors");
  svg.clear(plot);
  const px = r.pixels || [];
  if (!px.length) return svg.noData(plot);
  const [W, H] = res.image_size || [Math.max(...px.map((p) => p[0])), Math.max(...px.map((p) => p[1]))];
  const [vw, vh] = svg.viewSize(plot);
  const k = Math.min((vw - 20) / W, (vh - 20) / H);
  const ox = (vw - W * k) / 2, oy = (vh - H * k) / 2;
  const rms = res.rms_px || Math.sqrt(errs.reduce((s, e) => s + e[0] * e[0] + e[1] * e[1], 0) / Math.max(1, errs.length)) || 1;
  const mag = Math.max(1, Math.round((W * 0.02) / rms));   // an rms-sized error is drawn ~2 % of the width
  $("vec-scale").textContent = mag;
  svg.el("rect", { x: ox, y: oy, width: W * k, height: H * k, fill: "#05070a", class: "axis" }, plot);
  const g = svg.el("g", {}, plot);
  px.forEach((p, i) => {
    const e = errs[i] || [0, 0];
    const x = ox + p[0] * k, y = oy + p[1] * k;
    svg.el("line", { x1: x, y1: y, x2: x + e[0] * mag * k, y2: y + e[1] * mag * k, class: "vec" }, g);
  });
  svg.el("text", { x: ox + 4, y: oy + 12, text: `${W}×${H} px` }, plot);
}

function plotFit(plot, res, axis) {
  svg.clear(plot);
  const f = (res.step_fit || {})[axis];
  if (!f || !f.steps || !f.steps.length) return svg.noData(plot, `no ${axis} fit`);
  const [vw, vh] = svg.viewSize(plot);
  const top = [0, 0, vw, vh * 0.62], bottom = [0, vh * 0.62, vw, vh * 0.38];
  const degs = f.angles.map((a) => a / DEG);
  const scale = res[axis] && res[axis].scale, offset = (res[axis] && res[axis].offset) || 0;
  const [s0, s1] = svg.extent(f.steps);
  const a = svg.axes(plot, { box: top, xDomain: [s0, s1], yDomain: svg.extent(degs.concat(scale ? [(scale * s0 + offset) / DEG, (scale * s1 + offset) / DEG] : []), 0.08),
    yLabel: "angle (°)", margin: { l: 50, t: 6, b: 16, r: 10 } });
  if (scale) svg.el("line", { x1: a.x(s0), x2: a.x(s1), y1: a.y((scale * s0 + offset) / DEG), y2: a.y((scale * s1 + offset) / DEG), class: "fit" }, plot);
  f.steps.forEach((s, i) => svg.el("circle", { cx: a.x(s), cy: a.y(degs[i]), r: 2.4, class: "pt" }, plot));
  if (scale) svg.el("text", { x: a.plot[0] + 6, y: a.plot[1] + 12, class: "label",
    text: `${(scale / DEG * 3600).toFixed(4)}″/step, offset ${(offset / DEG).toFixed(4)}°` }, plot);
  const resid = (f.residuals || []).map((r) => (r / DEG) * 3600);
  const b = svg.axes(plot, { box: bottom, xDomain: [s0, s1], yDomain: svg.extent(resid.concat([0]), 0.15), xLabel: `${axis} steps`,
    yLabel: "res. (″)", margin: { l: 50, t: 4, b: 26, r: 10 }, yTicks: 3 });
  svg.el("line", { x1: b.plot[0], x2: b.plot[2], y1: b.y(0), y2: b.y(0), class: "axis" }, plot);
  f.steps.forEach((s, i) => {
    if (Number.isFinite(resid[i])) svg.el("line", { x1: b.x(s), x2: b.x(s), y1: b.y(0), y2: b.y(resid[i]), class: "vec" }, plot);
  });
}

/** Base frame, camera at the current pose (or home), world/board frame: top and side views. */
function plotFrames(res) {
  const head = selectedHead();
  const hasT = res.T_base_world && res.T_tilt_cam && res.K;
  if (!hasT) { svg.noData($("plot-top")); svg.noData($("plot-side")); return; }
  let pan = 0, tilt = 0;
  if (head && head.pan && head.tilt && res.pan && res.tilt) [pan, tilt] = anglesFromSteps(res, head.pan.steps, head.tilt.steps);
  const T_bc = T_base_cam(res, pan, tilt);
  const T_bw = res.T_base_world;
  const camC = [T_bc[0][3], T_bc[1][3], T_bc[2][3]];
  // frustum corners at a depth a fifth of the board distance
  const [W, H] = res.image_size || [2 * res.K[0][2], 2 * res.K[1][2]];
  const boardC = [T_bw[0][3], T_bw[1][3], T_bw[2][3]];
  const dist = Math.hypot(...boardC.map((v, i) => v - camC[i])) || 1;
  const z = dist * 0.22;
  const corners = [[0, 0], [W, 0], [W, H], [0, H]].map(([u, v]) => apply(T_bc, [(u - res.K[0][2]) / res.K[0][0] * z, (v - res.K[1][2]) / res.K[1][1] * z, z]));
  const board = res.board || (head && head.board) || null;
  let boardPoly;
  if (board && board.squares && board.square_length) {
    const bw = board.squares[0] * board.square_length, bh = board.squares[1] * board.square_length;
    boardPoly = [[0, 0, 0], [bw, 0, 0], [bw, bh, 0], [0, bh, 0]].map((p) => apply(T_bw, p));
  }
  const axisLen = dist * 0.15;
  const frames = [
    { name: "base", T: [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]] },
    { name: "cam", T: T_bc },
    { name: "world", T: T_bw },
  ];
  // the side view looks across the line of sight: horizontal = along the camera's heading
  const look = rotate(T_bc, [0, 0, 1]);
  let hx = look[0], hy = look[1];
  const n = Math.hypot(hx, hy) || 1; hx /= n; hy /= n;
  const views = [
    { svgEl: $("plot-top"), p: (q) => [q[0], q[1]], labels: ["x (m)", "y (m)"] },
    { svgEl: $("plot-side"), p: (q) => [q[0] * hx + q[1] * hy, q[2]], labels: ["along line of sight (m)", "z (m)"] },
  ];
  for (const v of views) {
    const plot = v.svgEl;
    svg.clear(plot);
    const pts = [[0, 0, 0], camC, boardC, ...corners, ...(boardPoly || [])].map(v.p);
    frames.forEach((f) => [0, 1, 2].forEach((k) => pts.push(v.p(apply(f.T, [k === 0 ? axisLen : 0, k === 1 ? axisLen : 0, k === 2 ? axisLen : 0])))));
    const a = svg.axes(plot, { xDomain: svg.extent(pts.map((p) => p[0]), 0.1), yDomain: svg.extent(pts.map((p) => p[1]), 0.12),
      xLabel: v.labels[0], yLabel: v.labels[1], equal: true, margin: { l: 44, b: 30, t: 8, r: 10 } });
    const P = (q) => { const [x, y] = v.p(q); return [a.x(x), a.y(y)]; };
    const poly = (qs, cls) => svg.el("polygon", { points: qs.map((q) => P(q).join(",")).join(" "), class: cls }, plot);
    if (boardPoly) poly(boardPoly, "board");
    // frustum: the four rays and the far rectangle
    corners.forEach((c) => { const [x1, y1] = P(camC), [x2, y2] = P(c); svg.el("line", { x1, y1, x2, y2, class: "cam" }, plot); });
    poly(corners, "cam");
    for (const f of frames) {
      const o = P(apply(f.T, [0, 0, 0]));
      ["frame-x", "frame-y", "frame-z"].forEach((cls, k) => {
        const e = P(apply(f.T, [k === 0 ? axisLen : 0, k === 1 ? axisLen : 0, k === 2 ? axisLen : 0]));
        svg.el("line", { x1: o[0], y1: o[1], x2: e[0], y2: e[1], class: cls }, plot);
      });
      const below = f.name === "base";   // base and camera nearly coincide: put their names apart
      svg.el("text", { x: o[0] + (below ? -6 : 6), y: o[1] + (below ? 14 : -6), "text-anchor": below ? "end" : "start",
        class: "label", text: f.name === "world" ? (boardPoly ? "board" : "world") : f.name }, plot);
    }
  }
}

function fillTable(res) {
  const dec = res.decoupled || {};
  const unc = res.uncertainty || {};
  let rows = [];
  const n = (v, d = 3) => (Number.isFinite(v) ? svg.fmt(v, d) : "—");
  const kRow = (name, i, j, key) => rows.push([name, dec.K && dec.K[i][j], res.K && res.K[i][j], unc[key], 2]);
  kRow("fx (px)", 0, 0, "fx"); kRow("fy (px)", 1, 1, "fy"); kRow("cx (px)", 0, 2, "cx"); kRow("cy (px)", 1, 2, "cy");
  ["k1", "k2", "p1", "p2", "k3"].forEach((k, i) => rows.push([k, dec.dist && dec.dist[i], res.dist && res.dist[i], null, 5]));
  const arcsec = (v) => (Number.isFinite(v) ? (v / DEG) * 3600 : v);
  for (const ax of ["pan", "tilt"]) {
    rows.push([`${ax} scale (″/step)`, arcsec(dec[ax] && dec[ax].scale), arcsec(res[ax] && res[ax].scale), arcsec(unc[`${ax}_scale`]), 5]);
    rows.push([`${ax} offset (°)`, dec[ax] && dec[ax].offset / DEG, res[ax] && res[ax].offset / DEG, null, 4]);
  }
  const tRows = (name, key) => {
    const Td = dec[key], Tr = res[key];
    ["x", "y", "z"].forEach((c, i) => rows.push([`${name} t${c} (mm)`, Td && Td[i][3] * 1000, Tr && Tr[i][3] * 1000,
      unc[`${key}_t`] && unc[`${key}_t`][i] * 1000, 2]));
    const rd = Td && rotvecFromT(Td), rr = Tr && rotvecFromT(Tr);
    ["x", "y", "z"].forEach((c, i) => rows.push([`${name} r${c} (°)`, rd && rd[i] / DEG, rr && rr[i] / DEG,
      unc[`${key}_rotvec`] && unc[`${key}_rotvec`][i] / DEG, 4]));
  };
  if (Number.isFinite(res.tilt_axis_offset)) rows.push(["tilt axis offset (mm)", null, res.tilt_axis_offset * 1000, null, 3]);
  if (Number.isFinite(res.tilt_axis_skew)) rows.push(["tilt axis skew (°)", null, res.tilt_axis_skew / DEG, null, 4]);
  rows.push(["rms (px)", dec.rms_px, res.rms_px, null, 4]);
  const put = (table, list) => {
    const tbody = $(table).querySelector("tbody");
    tbody.replaceChildren();
    for (const [name, d, r, u, digits] of list) {
      tbody.append(h("tr", {}, h("td", {}, name), h("td", { class: "num" }, n(d, digits)), h("td", { class: "num" }, n(r, digits)),
        h("td", { class: "num" }, Number.isFinite(u) ? "± " + svg.fmt(u, digits) : "")));
    }
  };
  put("result-table", rows);
  rows = [];
  tRows("T_tilt_cam", "T_tilt_cam");
  tRows("T_base_world", "T_base_world");
  put("result-table-frames", rows);
  fillSummary(res);
}

function fillSummary(res) {
  const dl = $("result-summary");
  dl.replaceChildren();
  const add = (k, v, cls) => dl.append(h("dt", {}, k), h("dd", { class: cls }, v));
  const sd = res.stations_detail || [];
  const used = sd.filter((s) => s.used !== false).length;
  add("method", `${res.method || "?"}${res.axis_model ? ", axis model " + res.axis_model : ""}`);
  add("stations", sd.length ? `${used} used of ${sd.length}` : String(res.stations ?? "?"));
  add("rms", `${Number.isFinite(res.rms_px) ? res.rms_px.toFixed(4) : "?"} px`, "num");
  if (res.residuals && res.residuals.errors) add("corners", `${res.residuals.errors.length} residuals plotted`);
  if (res.image_size) add("image", `${res.image_size[0]} × ${res.image_size[1]} px`);
  add("intrinsics", res.intrinsics_from ? `kept from calibration ${res.intrinsics_from}`
    : res.intrinsics && res.intrinsics.source === "given" ? "given" : "estimated from the run's views");
  if (res.created) add("created", new Date(res.created).toLocaleString());
  if (res.model_check) add("model check", res.model_check.message || (res.model_check.ok ? "ok" : "failed"), res.model_check.ok ? "" : "error");
  for (const w of res.warnings || []) add("warning", typeof w === "string" ? w : JSON.stringify(w), "error");
}

export function init() {
  setupForm();
  bus.on("select", () => {
    stopFollowing();
    run = null; shown = null;
    $("run-id").textContent = "—";
    $("run-state").textContent = "idle"; $("run-state").className = "pill";
    $("run-bar").style.width = "0"; $("run-pct").textContent = "0 %";
    $("run-elapsed").textContent = "elapsed —"; $("run-remaining").textContent = "remaining —";
    $("run-start").dataset.busy = "0"; $("run-cancel").dataset.busy = "1";
    applyRole($("view-calibration"));
    $("run-stations-grid").replaceChildren(); $("run-message").textContent = "";
    $("result-empty").hidden = false; $("result-body").hidden = true; $("result-id").textContent = "—";
    $("result-check").textContent = ""; $("result-check").className = "pill";
    loadHistory();
    const head = selectedHead();
    if (head && head.leased_by) follow(head.leased_by);
    else if (state.calibration) showResult(state.calibration, state.calibration.id || head.calibration);
  });
  bus.on("calibration", (cal) => {
    const head = selectedHead();
    if (cal && !shown && !run) showResult(cal, cal.id || (head && head.calibration));
  });
  let headCalibration;
  bus.on("head", (head) => {
    if (head.id !== state.selected) return;
    // activated elsewhere (another tab, the API, a run): the history's active row and buttons follow
    if ("calibration" in head && head.calibration !== headCalibration) {
      const first = headCalibration === undefined;
      headCalibration = head.calibration;
      if (!first && (head.calibration ?? null) !== (historyActive ?? null)) loadHistory();
    }
    if (head.leased_by && (!run || run.id !== head.leased_by)) follow(head.leased_by);
  });
  bus.on("tab", (tab) => { if (tab === "calibration") loadHistory(); });
}
