// Hand-off between heads (docs/triangulation.md): every calibrated head's live image side by side.
// Click a target in one: the others turn to look along its ray within the working range and draw the
// ray as a curve in their images (the epipolar curve, through their lens distortion, from the service's
// POST /targets/ray). Click the target on a curve: the service triangulates it (POST /targets/triangulate),
// every head turns to it (POST /targets/look), and the plan view shows the point, its uncertainty and rays.

import { api, attempt, toast } from "./api.js";
import { state, bus, $, h, may } from "./state.js";
import * as svg from "./svg.js";
import * as typed from "./handoff_typed.js";

const FRAME_MS = 600;
const tiles = new Map();     // head id -> {img, overlay, steps, size, busy}
let first = null;            // {head, pixel, pan_steps, tilt_steps}: the click that set the ray
let others = new Map();      // head id -> its part of the last /targets/ray answer
let observations = [];       // the clicks triangulated so far (first one first)
let result = null;           // the last triangulation
let looked = new Map();      // head id -> its part of the last look at the triangulated point
let rayWorld = null;         // {origin, direction, near, far} of the first click
let cals = new Map();        // head id -> its active calibration (for the plan view's "up")
let loopId = 0;
let curveTimer = null;
let typedTools = null;       // the hand-off by numbers (handoff_typed.js), where there are no images: the fleet front

function calibratedIds() {
  return [...state.heads.values()].filter((hd) => hd.calibration).map((hd) => hd.id);
}

function num(id, fallback) {
  const v = parseFloat($(id).value);
  return Number.isFinite(v) && v > 0 ? v : fallback;
}

function build() {
  const card = $("handoff-card");
  card.replaceChildren(
    h("div", { class: "card-head" },
      h("h3", {}, "Hand-off ", h("span", { class: "muted" }, "several heads, one world")),
      h("label", { class: "inline" }, "range", h("input", { id: "handoff-near", type: "number", step: "0.1", min: "0.05", value: "0.5", class: "narrow", "aria-label": "range from (m)" }),
        "–", h("input", { id: "handoff-far", type: "number", step: "0.5", min: "0.1", value: "8", class: "narrow", "aria-label": "range to (m)" }), "m"),
      h("label", { class: "inline", title: "how precisely you click: the pixels' noise, 1 sigma" }, "click ±",
        h("input", { id: "handoff-sigma", type: "number", step: "0.5", min: "0.1", value: "3", class: "narrow" }), "px"),
      h("button", { class: "ghost small", id: "handoff-clear", onclick: clear }, "clear")),
    h("div", { class: "handoff-body", id: "handoff-body" },
      h("div", { class: "handoff-tiles", id: "handoff-tiles" }),
      h("div", { class: "handoff-typed", id: "handoff-typed", hidden: true }),
      h("figure", { class: "handoff-plan" },
        h("figcaption", {}, "Plan view (looking down the heads' pan axes)"),
        svg.el("svg", { id: "handoff-plan", viewBox: "0 0 420 320" }),
        h("div", { class: "handoff-result", id: "handoff-result" }))),
    h("p", { class: "hint", id: "handoff-hint" }));
  hint();
}

function hint() {
  const el = $("handoff-hint");
  if (!el) return;
  const few = calibratedIds().length < 2;
  $("handoff-body").hidden = few;
  // folded to its title and why while it can't be used: its tools would only take room on the first screen
  $("handoff-card").classList.toggle("folded", few);
  if (calibratedIds().length < 2) el.textContent = "Hand-off needs two or more calibrated heads that saw the board in one place.";
  else if (state.fleet) el.textContent = result ? "Triangulated: the point is in the world fields; Look turns the ticked heads to it." :
    "Heads in different world frames are refused together: untick the heads of another world.";
  else if (!first) el.textContent = "Click a target in one head's image: the other heads turn to look along its ray.";
  else if (!result) el.textContent = `Ray of ${first.head} set. Click the target where it lies on the curve in another head's image to triangulate it.`;
  else el.textContent = "Triangulated; every head turns to it. Click on another curve to add a head, or in any image to start again.";
}

function clear() {
  first = null; result = null; rayWorld = null;
  others = new Map(); observations = []; looked = new Map();
  for (const t of tiles.values()) drawTile(t);
  drawPlan();
  $("handoff-result").textContent = "";
  hint();
}

// -- tiles: one live image per calibrated head ----------------------------------------------------

function renderTiles() {
  const box = $("handoff-tiles");
  if (!box) return;
  // one calibrated head has nobody to hand over to: no tiles, no extra snapshots; the fleet has no images
  const ids = calibratedIds().length >= 2 && !state.fleet ? calibratedIds() : [];
  if (typedTools) typedTools.refresh();
  for (const id of [...tiles.keys()]) if (!ids.includes(id)) { tiles.get(id).el.remove(); tiles.delete(id); }
  for (const id of ids) {
    if (tiles.has(id)) continue;
    const img = h("img", { alt: `camera of ${id}` });
    const overlay = svg.el("svg", { class: "overlay" });
    const el = h("div", { class: "handoff-tile", dataset: { head: id }, id: `handoff-tile-${id}` },
      h("div", { class: "handoff-title" }, id, h("span", { class: "muted", id: `handoff-steps-${id}` })),
      h("div", { class: "camera-wrap" }, img, overlay));
    const t = { id, el, img, overlay, steps: null, size: null };
    img.addEventListener("click", (e) => onClick(t, e));
    tiles.set(id, t);
    box.append(el);
  }
  hint();
}

async function headSteps(id) {
  const hd = await api(`/heads/${encodeURIComponent(id)}`, { timeout: 3000 });
  if (!hd.pan || !hd.tilt || hd.pan.steps === null || hd.moving || hd.position_source !== "unit") return null;
  return [hd.pan.steps, hd.tilt.steps];
}

/** A snapshot and the steps it was taken at (null while the head moves: such an image says nowhere). */
async function frame(t) {
  const before = await headSteps(t.id).catch(() => null);
  const blob = await api(`/heads/${encodeURIComponent(t.id)}/snapshot`, { blob: true, timeout: 5000 });
  const after = await headSteps(t.id).catch(() => null);
  const still = before && after && before[0] === after[0] && before[1] === after[1] ? after : null;
  await new Promise((resolve) => {
    const url = URL.createObjectURL(blob);
    t.img.onload = () => { if (t.url) URL.revokeObjectURL(t.url); t.url = url; resolve(); };
    t.img.onerror = () => { URL.revokeObjectURL(url); resolve(); };
    t.img.src = url;
  });
  t.size = [t.img.naturalWidth, t.img.naturalHeight];
  const changed = String(t.steps) !== String(still);
  t.steps = still;
  t.el.dataset.steps = still ? still.join(",") : "";
  $(`handoff-steps-${t.id}`).textContent = still ? ` pan ${still[0]} · tilt ${still[1]} steps` : " moving…";
  if (changed && first && t.id !== first.head && still) scheduleCurves();
  drawTile(t);
}

async function loop(id) {
  while (id === loopId) {
    const on = state.tab === "operate" && !document.hidden && $("handoff-card");
    if (on) await Promise.all([...tiles.values()].map((t) => frame(t).catch(() => null)));
    await new Promise((r) => setTimeout(r, on ? FRAME_MS : 500));
  }
}

function pixelOf(t, e) {
  const rect = t.img.getBoundingClientRect();
  return [((e.clientX - rect.left) / rect.width) * t.img.naturalWidth,
    ((e.clientY - rect.top) / rect.height) * t.img.naturalHeight];
}

function drawTile(t) {
  const o = t.overlay;
  svg.clear(o);
  if (!t.size) return;
  const [W, H] = t.size;
  o.setAttribute("viewBox", `0 0 ${W} ${H}`);
  o.setAttribute("preserveAspectRatio", "none");
  const part = others.get(t.id);
  if (first && t.id !== first.head && part && part.curve && t.steps
      && part.pan_steps === t.steps[0] && part.tilt_steps === t.steps[1]) {
    // the curve in pieces where it is seen (null: behind the camera or past the lens model)
    let run = [];
    const runs = [];
    for (const p of part.curve) { if (p) run.push(p); else if (run.length) { runs.push(run); run = []; } }
    if (run.length) runs.push(run);
    for (const r of runs) {
      svg.el("polyline", { class: "epipolar", points: r.map((p) => `${p[0].toFixed(1)},${p[1].toFixed(1)}`).join(" ") }, o);
    }
  }
  const here = (steps) => t.steps && steps[0] === t.steps[0] && steps[1] === t.steps[1];
  // a click is drawn while the image it was made in is the one shown
  for (const ob of observations) {
    if (ob.head === t.id && here([ob.pan_steps, ob.tilt_steps])) {
      svg.el("circle", { cx: ob.pixel[0], cy: ob.pixel[1], r: W / 90, class: "handoff-click" }, o);
    }
  }
  // where the triangulated point is now, once the head has turned to it
  const seen = looked.get(t.id);
  if (result && seen && seen.predicted_pixel && seen.predicted_pixel[0] !== null && here([seen.pan.steps, seen.tilt.steps])) {
    const [u, v] = seen.predicted_pixel, r = W / 45;
    svg.el("circle", { cx: u, cy: v, r, class: "handoff-target" }, o);
    svg.el("line", { x1: u - 2 * r, x2: u + 2 * r, y1: v, y2: v, class: "handoff-target" }, o);
    svg.el("line", { x1: u, x2: u, y1: v - 2 * r, y2: v + 2 * r, class: "handoff-target" }, o);
  }
}

// -- the clicks -------------------------------------------------------------------------------------

async function onClick(t, e) {
  if (!t.size) return;
  if (!t.steps) { toast(`${t.id} is moving: click once it has stopped`, "info", "hand-off"); return; }
  const [u, v] = pixelOf(t, e);
  const ob = { head: t.id, pixel: [+u.toFixed(2), +v.toFixed(2)], pan_steps: t.steps[0], tilt_steps: t.steps[1] };
  if (!first || t.id === first.head || result && !others.has(t.id)) return startRay(ob);
  return addObservation(ob);
}

async function startRay(ob) {
  first = ob; result = null; observations = [ob]; others = new Map(); looked = new Map();
  $("handoff-result").textContent = "";
  hint();
  const heads = calibratedIds().filter((id) => id !== ob.head);
  const near = num("handoff-near", 0.5), far = Math.max(num("handoff-far", 8), near * 1.01);
  const r = await attempt("hand-off ray", () => api("/targets/ray", { method: "POST",
    body: { head: ob.head, pixel: ob.pixel, pan_steps: ob.pan_steps, tilt_steps: ob.tilt_steps, heads, near, far, samples: 160 } }));
  if (!r) return;
  rayWorld = { origin: r.origin, direction: r.direction, near: r.near, far: r.far };
  for (const part of r.heads) others.set(part.head, part);
  for (const t of tiles.values()) drawTile(t);
  drawPlan();
  // every other head turns to the middle of the range along the ray, then shows the curve from there
  if (may("operator")) {
    await Promise.all(r.heads.filter((p) => p.aim).map((p) => attempt(`look ${p.head}`, () =>
      api("/targets/look", { method: "POST", body: { world: p.aim, heads: [p.head] } }))));
  }
  scheduleCurves();
}

function scheduleCurves() {
  clearTimeout(curveTimer);
  curveTimer = setTimeout(refreshCurves, 250);
}

/** The ray in every other head's image at where it stands now (after its move). */
async function refreshCurves() {
  if (!first) return;
  const heads = [...tiles.values()].filter((t) => t.id !== first.head && t.steps).map((t) => t.id);
  if (!heads.length) return;
  const r = await api("/targets/ray", { method: "POST", body: { head: first.head, pixel: first.pixel,
    pan_steps: first.pan_steps, tilt_steps: first.tilt_steps, heads, near: rayWorld.near, far: rayWorld.far, samples: 160 } })
    .catch(() => null);
  if (!r || !first || r.head !== first.head) return;
  for (const part of r.heads) others.set(part.head, part);
  for (const t of tiles.values()) drawTile(t);
  drawPlan();
}

async function addObservation(ob) {
  observations = observations.filter((o) => o.head !== ob.head).concat([ob]);
  for (const t of tiles.values()) drawTile(t);
  const r = await attempt("triangulate", () => api("/targets/triangulate", { method: "POST",
    body: { observations, sigma_px: num("handoff-sigma", 3) } }));
  if (!r) { observations = observations.filter((o) => o !== ob); for (const t of tiles.values()) drawTile(t); return; }
  result = r;
  showResult();
  drawPlan();
  hint();
  if (may("operator")) {
    const look = await attempt("look", () => api("/targets/look", { method: "POST", body: { world: r.world, heads: calibratedIds() } }));
    if (look) {
      looked = new Map(look.heads.filter((x) => x.accepted).map((x) => [x.head, x]));
      const refused = look.heads.filter((x) => !x.accepted);
      if (refused.length) toast(refused.map((x) => `${x.head}: ${x.detail}`).join("; "), "error", "look refused");
    }
  }
}

function showResult() {
  const r = result;
  const f = (x) => (x >= 0 ? " " : "") + x.toFixed(3);
  $("handoff-result").replaceChildren(
    h("div", { id: "handoff-world" }, `point (${r.world.map(f).join(", ")}) m`),
    h("div", { class: "muted" }, `±1σ (${r.std_m.map((s) => (1e3 * s).toFixed(1)).join(", ")}) mm · rays cross at ${r.angle_deg.toFixed(1)}° · ` +
      `residuals ${r.residuals_px.map((x) => x.toFixed(2)).join(", ")} px · from ${r.heads.join(", ")}`));
}

// -- the plan view ------------------------------------------------------------------------------------

function sub(a, b) { return a.map((x, i) => x - b[i]); }
function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
function unit(a) { const n = Math.hypot(...a); return a.map((x) => x / n); }

/** The horizontal plane's axes (world frame): perpendicular to the heads' mean pan axis. */
function planAxes() {
  let up = [0, 0, 0];
  for (const cal of cals.values()) {
    const T = cal.T_base_world;            // the base's z (pan axis) in the world is T6's third row
    if (T) up = up.map((x, i) => x + T[2][i]);
  }
  if (Math.hypot(...up) < 1e-9) up = [0, -1, 0];
  up = unit(up);
  let e1 = sub([1, 0, 0], up.map((x) => x * up[0]));
  if (Math.hypot(...e1) < 1e-6) e1 = sub([0, 0, 1], up.map((x) => x * up[2]));
  e1 = unit(e1);
  return [e1, cross(up, e1)];
}

function drawPlan() {
  const plot = $("handoff-plan");
  if (!plot) return;
  svg.clear(plot);
  const [W, H] = svg.viewSize(plot);
  const [e1, e2] = planAxes();
  const P = (X) => [dot(X, e1), dot(X, e2)];
  const items = [];   // world points to fit
  const cams = new Map();
  const rays = [];
  if (rayWorld && first) {
    const a = rayWorld.origin.map((o, i) => o + rayWorld.near * rayWorld.direction[i]);
    const b = rayWorld.origin.map((o, i) => o + rayWorld.far * rayWorld.direction[i]);
    rays.push({ head: first.head, from: rayWorld.origin, a, b, kind: "first" });
    cams.set(first.head, rayWorld.origin);
    for (const part of others.values()) if (part.camera_world) cams.set(part.head, part.camera_world);
  }
  if (result) {
    for (const ob of result.observations) {
      cams.set(ob.head, ob.camera_world);
      rays.push({ head: ob.head, from: ob.camera_world, a: ob.camera_world, b: result.world, kind: "obs" });
    }
  }
  for (const c of cams.values()) items.push(c);
  for (const r of rays) items.push(r.a, r.b);
  items.push([0, 0, 0]);
  const pts = items.map(P);
  const xs = pts.map((p) => p[0]), ys = pts.map((p) => p[1]);
  let [x0, x1] = svg.extent(xs, 0.12), [y0, y1] = svg.extent(ys, 0.12);
  // equal scale on both axes
  const s = Math.min((W - 30) / (x1 - x0), (H - 30) / (y1 - y0));
  const cx = (x0 + x1) / 2, cy = (y0 + y1) / 2;
  const X = (p) => W / 2 + (p[0] - cx) * s, Y = (p) => H / 2 - (p[1] - cy) * s;
  const at = (w) => { const p = P(w); return [X(p), Y(p)]; };
  // the world origin (the board's corner) and a metre scale bar
  const [ox, oy] = at([0, 0, 0]);
  svg.el("circle", { cx: ox, cy: oy, r: 3, class: "plan-origin" }, plot);
  svg.el("text", { x: ox - 6, y: oy - 6, class: "plan-label", "text-anchor": "end", text: "world origin (board)" }, plot);
  const bar = Math.pow(10, Math.floor(Math.log10(100 / s)));
  svg.el("line", { x1: 12, x2: 12 + bar * s, y1: H - 12, y2: H - 12, class: "plan-scale" }, plot);
  svg.el("text", { x: 12, y: H - 16, class: "plan-label", text: `${bar} m` }, plot);
  for (const r of rays) {
    const [ax, ay] = at(r.a), [bx, by] = at(r.b);
    svg.el("line", { x1: ax, y1: ay, x2: bx, y2: by, class: `plan-ray ${r.kind}`, "data-head": r.head }, plot);
  }
  for (const [id, c] of cams) {
    const [x, y] = at(c);
    svg.el("circle", { cx: x, cy: y, r: 4.5, class: "plan-cam", "data-head": id }, plot);
    svg.el("text", { x: x + 7, y: y + 4, class: "plan-label", text: id }, plot);
  }
  if (result) {
    const [x, y] = at(result.world);
    // the covariance in the plane: C2 = A C A^T with A's rows e1, e2
    const C = result.covariance;
    const A = [e1, e2];
    const C2 = A.map((ri) => A.map((rj) => dot(ri, [0, 1, 2].map((k) => dot(C[k], rj)))));
    const tr = C2[0][0] + C2[1][1], det = C2[0][0] * C2[1][1] - C2[0][1] * C2[1][0];
    const l1 = tr / 2 + Math.sqrt(Math.max(tr * tr / 4 - det, 0)), l2 = Math.max(tr - l1, 0);
    const ang = Math.atan2(l1 - C2[0][0], C2[0][1] || 1e-30) * 180 / Math.PI;
    const r1 = 2 * Math.sqrt(l1) * s, r2 = 2 * Math.sqrt(l2) * s;       // 2 sigma, in plot units
    // magnified by 1, 2, 5, 10, 20, ... until its long axis is 8 plot units or more
    let mag = 1;
    for (let k = 0; r1 * mag < 8 && k < 30; k++) mag = [1, 2, 5][(k + 1) % 3] * Math.pow(10, Math.floor((k + 1) / 3));
    svg.el("ellipse", { id: "plan-ellipse", cx: x, cy: y, rx: r1 * mag, ry: r2 * mag,
      transform: `rotate(${-ang} ${x} ${y})`, class: "plan-ellipse" }, plot)
      .appendChild(svg.el("title", { text: `2σ ellipse${mag > 1 ? ` magnified ×${mag}` : ""}` }));
    svg.el("circle", { id: "plan-point", cx: x, cy: y, r: 3.5, class: "plan-point" }, plot);
    svg.el("text", { x: x + 8, y: y - 8, class: "plan-label",
      text: `2σ ellipse${mag > 1 ? ` ×${mag}` : ""}` }, plot);
  }
}

async function loadCalibrations() {
  for (const id of state.fleet ? [] : calibratedIds()) {   // calibrations stay on the hosts, too
    const hd = state.heads.get(id);
    const have = cals.get(id);
    if (have && have.id === hd.calibration) continue;
    const cal = await api(`/heads/${encodeURIComponent(id)}/calibration`).catch(() => null);
    if (cal) cals.set(id, Object.assign({ id: hd.calibration }, cal));
  }
  drawPlan();
}

export function init() {
  if (!$("handoff-card")) return;
  build();
  let known = "";
  bus.on("head", () => {
    const ids = calibratedIds().join(",") + "|" + [...state.heads.values()].map((hd) => hd.calibration).join(",");
    if (ids === known) return;
    known = ids;
    renderTiles();
    loadCalibrations();
    loopId += 1;
    loop(loopId);
  });
  bus.on("tab", () => drawPlan());
  bus.on("fleet", useNumbers);
  if (state.fleet) useNumbers();
  drawPlan();
}

/** No images to click: the typed tools instead of the tiles, their answers drawn as a click's would be. */
function useNumbers() {
  if (typedTools) return;
  const box = $("handoff-typed");
  box.hidden = false;
  $("handoff-tiles").hidden = true;
  $("handoff-near").closest("label").hidden = true;   // the range is a ray's, and rays are drawn on images
  typedTools = typed.build(box, calibratedIds, {
    result(r) {
      first = null; rayWorld = null; others = new Map();
      result = r; observations = r.observations; looked = new Map();
      showResult(); drawPlan(); hint();
    },
    looked(look) {
      looked = new Map(look.heads.filter((x) => x.accepted).map((x) => [x.head, x]));
      drawPlan(); hint();
    },
  });
  renderTiles();
}
