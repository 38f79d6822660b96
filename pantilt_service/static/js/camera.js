// The live camera: the head's MJPEG stream (one connection, each frame as the camera gives it),
// a crosshair at the principal point, click to centre.

import { api, attempt, openStream, toast } from "./api.js";
import { state, bus, $, selectedHead } from "./state.js";
import { parts } from "./mjpeg.js";
import * as svg from "./svg.js";

const RETRY_MS = 1500;
let loopId = 0;
let objectUrl = null;
let frames = [];
let shownHead = null;   // whose frame is on screen: a click centres that head only
let pending = null;     // the newest frame not drawn yet (a frame arriving while one decodes replaces it)
let decoding = false;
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

function wanted(headId) {
  return state.selected === headId && $("cam-live").checked && state.tab === "operate" && !document.hidden;
}

async function loop(id) {
  while (id === loopId) {
    const headId = state.selected;
    if (!headId || !wanted(headId)) {
      await sleep(300);
      continue;
    }
    const ctl = new AbortController();
    const watch = setInterval(() => { if (id !== loopId || !wanted(headId)) ctl.abort(); }, 250);
    let why = "";
    try {
      const res = await openStream(`/heads/${encodeURIComponent(headId)}/stream.mjpeg`, { signal: ctl.signal, timeout: 15000 });
      for await (const jpeg of parts(res)) {
        if (ctl.signal.aborted) break;
        offer(jpeg, headId, id);
      }
      why = "the camera stopped sending";
    } catch (e) {
      why = e.detail || e.message;
    } finally {
      clearInterval(watch);
      ctl.abort();   // ends the connection: the service stops reading the camera for us
    }
    if (id !== loopId || !wanted(headId)) continue;   // unwatched: not a failure
    $("camera-empty").hidden = false;
    $("camera-empty").textContent = `no image: ${why}`;
    await sleep(RETRY_MS);
  }
}

function offer(blob, headId, id) {
  pending = { blob, headId, id };
  if (!decoding) showNext();
}

function showNext() {
  const next = pending;
  pending = null;
  if (!next || next.id !== loopId) { decoding = false; return; }
  decoding = true;
  const img = $("camera");
  const url = URL.createObjectURL(next.blob);
  img.onload = () => {
    if (objectUrl) URL.revokeObjectURL(objectUrl);
    objectUrl = url;
    if (next.id !== loopId) { showNext(); return; }   // the head changed while it decoded: stays hidden
    const resized = keepBox(img.naturalWidth, img.naturalHeight);
    const first = shownHead !== next.headId;
    shownHead = next.headId;
    img.classList.remove("stale");
    $("camera-empty").hidden = true;
    if (first || resized) { drawOverlay(); bus.emit("camera-size"); }
    countFrame();
    showNext();
  };
  img.onerror = () => { URL.revokeObjectURL(url); showNext(); };
  img.src = url;
}

/** The image's box follows the camera's aspect, so nothing below it moves as frames come and go. */
function keepBox(w, h) {
  const wrap = $("camera-wrap");
  const ratio = `${w} / ${h}`;
  if (!w || !h || wrap.style.aspectRatio === ratio) return false;
  wrap.style.aspectRatio = ratio;
  return true;
}

function countFrame() {
  const img = $("camera");
  img.dataset.frames = String((+img.dataset.frames || 0) + 1);   // frames drawn (tests wait on it)
  const now = performance.now();
  frames.push(now);
  frames = frames.filter((t) => t > now - 3000);
  $("cam-fps").textContent = frames.length > 1 ? `${(frames.length / 3).toFixed(1)} fps` : "";
}

function sleep(ms) { return new Promise((r) => setTimeout(r, ms)); }

/** Pixel in image coordinates under a mouse event (the image is scaled by CSS). */
export function pixelFromEvent(e) {
  const img = $("camera");
  const rect = img.getBoundingClientRect();
  const [W, H] = [img.naturalWidth, img.naturalHeight];
  return [((e.clientX - rect.left) / rect.width) * W, ((e.clientY - rect.top) / rect.height) * H];
}

/**
 * The depth to send: only one the operator typed. In "board plane" mode none is sent and the
 * service intersects the ray with the calibration's board plane, through the lens distortion.
 */
function typedDepth() {
  if ($("depth-mode").value !== "typed") return { depth: undefined, why: "board plane" };
  const d = parseFloat($("depth-value").value);
  return Number.isFinite(d) && d > 0 ? { depth: d, why: "typed" } : null;
}

function setupClick() {
  $("camera").addEventListener("click", async (e) => {
    const head = selectedHead();
    if (!head || !$("camera").naturalWidth || shownHead !== head.id) return;   // not this head's image (yet)
    if (state.follow) { bus.emit("camera-click", { head: head.id, pixel: pixelFromEvent(e) }); return; }   // track.js
    const chosen = typedDepth();
    if (!chosen) {
      toast("type a depth in metres (a positive number), or choose \"board plane\"", "error", "centre");
      return;
    }
    const { depth, why } = chosen;
    const [u, v] = pixelFromEvent(e);
    clickMark = [u, v];
    clickMark.sawMoving = false;
    drawOverlay();
    const body = { pixel: [+u.toFixed(2), +v.toFixed(2)] };
    if (depth !== undefined) body.depth = +depth.toFixed(4);
    const r = await attempt("centre", () => api(`/heads/${encodeURIComponent(head.id)}/center`, { method: "POST", body }));
    if (r) {
      if (r.pan && r.tilt) state.lastTarget.set(head.id, { pan: r.pan, tilt: r.tilt });
      toast(`centring (${u.toFixed(0)}, ${v.toFixed(0)}) px, ${depth ? `depth ${depth.toFixed(2)} m (${why})` : `where it meets the ${why}`}` +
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
  $("depth-value").disabled = mode !== "typed";
  $("camera-hint").textContent = cal
    ? `Click the image to centre that point. Crosshair: principal point of ${cal.id || "the active calibration"}.`
    : "Click the image to centre that point (needs an active calibration). Crosshair: image centre.";
}

export function init() {
  setupClick();
  bus.on("select", () => {
    loopId += 1;
    clickMark = null;
    pending = null;
    // the last head's frame is hidden, not removed: its box stays until this head's first frame
    $("camera").classList.add("stale");
    shownHead = null;
    $("camera-empty").hidden = false;
    $("camera-empty").textContent = "loading…";
    loop(loopId);
  });
  bus.on("calibration", (cal) => {
    if (!$("camera").naturalWidth && cal && cal.image_size) keepBox(cal.image_size[0], cal.image_size[1]);
    drawOverlay();
    updateHint();
  });
  bus.on("head", (head) => {
    if (head.id !== state.selected || !clickMark) return;
    if (head.moving) clickMark.sawMoving = true;
    else if (clickMark.sawMoving) { clickMark = null; drawOverlay(); }
  });
  window.addEventListener("resize", drawOverlay);
}
