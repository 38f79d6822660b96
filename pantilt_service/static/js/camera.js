// The live camera: snapshots fetched back to back (a new one as soon as the last has
// loaded, at most ~5 fps), a crosshair at the principal point, click to centre.

import { api, attempt, toast } from "./api.js";
import { state, bus, $, selectedHead } from "./state.js";
import { boardPlaneHit } from "./geom.js";
import * as svg from "./svg.js";

const MIN_INTERVAL_MS = 200;
let loopId = 0;
let objectUrl = null;
let frames = [];
let clickMark = null;   // [u, v] of the last click, drawn until the next move ends

function imageSize() {
  const img = $("camera");
  if (img.naturalWidth) return [img.naturalWidth, img.naturalHeight];
  const cal = state.calibration;
  return cal && cal.image_size ? cal.image_size : null;
}

function principalPoint() {
  const cal = state.calibration;
  if (cal && cal.K) return { pp: [cal.K[0][2], cal.K[1][2]], from: "K" };
  const size = imageSize();
  return size ? { pp: [size[0] / 2, size[1] / 2], from: "centre" } : null;
}

function drawOverlay() {
  const o = $("camera-overlay");
  const size = imageSize();
  svg.clear(o);
  if (!size) return;
  o.setAttribute("viewBox", `0 0 ${size[0]} ${size[1]}`);
  o.setAttribute("preserveAspectRatio", "none");
  const p = principalPoint();
  if (p) {
    const [u, v] = p.pp, r = size[0] / 40;
    svg.el("line", { x1: u - 3 * r, x2: u - r * 0.6, y1: v, y2: v, class: "cross" }, o);
    svg.el("line", { x1: u + r * 0.6, x2: u + 3 * r, y1: v, y2: v, class: "cross" }, o);
    svg.el("line", { x1: u, x2: u, y1: v - 3 * r, y2: v - r * 0.6, class: "cross" }, o);
    svg.el("line", { x1: u, x2: u, y1: v + r * 0.6, y2: v + 3 * r, class: "cross" }, o);
    svg.el("circle", { cx: u, cy: v, r, class: "cross-c", id: "crosshair" }, o)
      .appendChild(svg.el("title", { text: p.from === "K" ? "principal point (active calibration)" : "image centre (no calibration)" }));
  }
  if (clickMark) {
    svg.el("circle", { cx: clickMark[0], cy: clickMark[1], r: size[0] / 70, class: "click" }, o);
  }
}

async function loop(id) {
  while (id === loopId) {
    const head = selectedHead();
    if (!head || !$("cam-live").checked || state.tab !== "operate" || document.hidden) {
      await sleep(300);
      continue;
    }
    const t0 = performance.now();
    try {
      const blob = await api(`/heads/${encodeURIComponent(head.id)}/snapshot`, { blob: true, timeout: 5000 });
      if (id !== loopId) break;
      await show(blob);
      frames.push(performance.now());
      frames = frames.filter((t) => t > performance.now() - 3000);
      $("cam-fps").textContent = frames.length > 1 ? `${(frames.length / 3).toFixed(1)} fps` : "";
    } catch (e) {
      $("camera-empty").hidden = false;
      $("camera-empty").textContent = `no image: ${e.detail || e.message}`;
      await sleep(1500);
    }
    const dt = performance.now() - t0;
    if (dt < MIN_INTERVAL_MS) await sleep(MIN_INTERVAL_MS - dt);
  }
}

function show(blob) {
  return new Promise((resolve) => {
    const img = $("camera");
    const url = URL.createObjectURL(blob);
    const first = !img.naturalWidth;
    img.onload = () => {
      if (objectUrl) URL.revokeObjectURL(objectUrl);
      objectUrl = url;
      $("camera-empty").hidden = true;
      if (first) drawOverlay();
      resolve();
    };
    img.onerror = () => { URL.revokeObjectURL(url); resolve(); };
    img.src = url;
  });
}

function sleep(ms) { return new Promise((r) => setTimeout(r, ms)); }

/** Pixel in image coordinates under a mouse event (the image is scaled by CSS). */
export function pixelFromEvent(e) {
  const img = $("camera");
  const rect = img.getBoundingClientRect();
  const [W, H] = [img.naturalWidth, img.naturalHeight];
  return [((e.clientX - rect.left) / rect.width) * W, ((e.clientY - rect.top) / rect.height) * H];
}

function suggestedDepth(head, u, v) {
  const mode = $("depth-mode").value;
  if (mode === "none") return { depth: undefined, why: "service default" };
  if (mode === "typed") {
    const d = parseFloat($("depth-value").value);
    return Number.isFinite(d) && d > 0 ? { depth: d, why: "typed" } : { depth: undefined, why: "service default" };
  }
  const cal = state.calibration;
  if (cal && head.pan && head.tilt) {
    try {
      const hit = boardPlaneHit(cal, head.pan.steps, head.tilt.steps, u, v);
      // the service takes depth as metres along the ray
      if (hit) return { depth: hit.range, why: "board plane" };
    } catch (_) { /* fall through to the typed value */ }
  }
  const d = parseFloat($("depth-value").value);
  return { depth: Number.isFinite(d) && d > 0 ? d : undefined, why: "typed (ray misses the board plane)" };
}

function setupClick() {
  $("camera").addEventListener("click", async (e) => {
    const head = selectedHead();
    if (!head || !$("camera").naturalWidth) return;
    const [u, v] = pixelFromEvent(e);
    clickMark = [u, v];
    clickMark.sawMoving = false;
    drawOverlay();
    const { depth, why } = suggestedDepth(head, u, v);
    const body = { pixel: [+u.toFixed(2), +v.toFixed(2)] };
    if (depth !== undefined) body.depth = +depth.toFixed(4);
    const r = await attempt("centre", () => api(`/heads/${encodeURIComponent(head.id)}/center`, { method: "POST", body }));
    if (r) {
      if (r.pan && r.tilt) state.lastTarget.set(head.id, { pan: r.pan, tilt: r.tilt });
      toast(`centring (${u.toFixed(0)}, ${v.toFixed(0)}) px, depth ${depth ? depth.toFixed(2) + " m" : "default"} (${why})` +
        (r.error_px !== undefined ? `, predicted error ${(+r.error_px).toFixed(2)} px` : "") +
        (r.outside_coverage ? "; that pixel lies beyond where the calibration saw the board: the lens model is extrapolated there" : ""));
    } else {
      clickMark = null;
      drawOverlay();
    }
  });
  $("depth-mode").addEventListener("change", updateHint);
}

function updateHint() {
  const cal = state.calibration;
  const mode = $("depth-mode").value;
  $("depth-value").disabled = mode === "none";
  $("camera-hint").textContent = cal
    ? `Click the image to centre that point. Crosshair: principal point of ${cal.id || "the active calibration"}.`
    : "Click the image to centre that point (needs an active calibration). Crosshair: image centre.";
}

export function init() {
  setupClick();
  bus.on("select", () => {
    loopId += 1;
    clickMark = null;
    const img = $("camera");
    img.removeAttribute("src");
    $("camera-empty").hidden = false;
    $("camera-empty").textContent = "loading…";
    loop(loopId);
  });
  bus.on("calibration", () => { drawOverlay(); updateHint(); });
  bus.on("head", (head) => {
    if (head.id !== state.selected || !clickMark) return;
    if (head.moving) clickMark.sawMoving = true;
    else if (clickMark.sawMoving) { clickMark = null; drawOverlay(); }
  });
  window.addEventListener("resize", drawOverlay);
}
