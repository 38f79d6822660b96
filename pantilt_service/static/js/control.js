// The selected head: live readout, limits plot, jog (WebSocket with a POST-velocity
// fallback), go-to, home and presets.

import { api, attempt, toast, getToken, BASE, showError } from "./api.js";
import { state, bus, $, h, deg, applyRole, may, selectedHead } from "./state.js";
import * as svg from "./svg.js";

const KEEPALIVE_MS = 150;

// -- readout and limits plot -----------------------------------------------------------------

function limitsDeg(head) {
  const L = head.limits || {};
  if (L.pan_deg && L.tilt_deg) return [L.pan_deg, L.tilt_deg];
  const r = L.resolution_deg || {};
  const perStep = (ax) => r[ax] || (head[ax] && head[ax].steps ? head[ax].deg / head[ax].steps : null);
  const p = perStep("pan"), t = perStep("tilt");
  if (L.pan_steps && L.tilt_steps && p && t) return [L.pan_steps.map((s) => s * p), L.tilt_steps.map((s) => s * t)];
  return null;   // unknown: the plot shows the position without a limits box
}

let presets = [];
const trail = [];

export function renderHead(head) {
  if (!head) return;
  $("head-title").textContent = head.id + (head.protocol ? `  ·  ${head.protocol}` : "");
  const ms = head.move_status || (head.moving ? "MOVING" : "IDLE");
  const pill = $("move-status");
  pill.textContent = head.connected === false ? "OFFLINE" : ms;
  pill.className = "pill " + (head.connected === false ? "UNKNOWN" : ms);
  $("pan-deg").textContent = deg(head.pan && head.pan.deg);
  $("tilt-deg").textContent = deg(head.tilt && head.tilt.deg);
  $("pan-steps").textContent = head.pan ? `${head.pan.steps} steps` : "";
  $("tilt-steps").textContent = head.tilt ? `${head.tilt.steps} steps` : "";

  const facts = $("head-facts");
  facts.replaceChildren();
  const fact = (k, v, cls) => { facts.append(h("dt", {}, k), h("dd", { class: cls }, v)); };
  fact("link", head.connected ? "up" : "down");
  fact("position", head.position_source || "—");
  fact("calibration", head.calibration || "none");
  if (head.leased_by) fact("leased by", head.leased_by);
  if (head.error) fact("error", head.error, "error");
  const lim = limitsDeg(head);
  fact("limits", lim ? `pan ${deg(lim[0][0], 1)}…${deg(lim[0][1], 1)}°, tilt ${deg(lim[1][0], 1)}…${deg(lim[1][1], 1)}°` : "unknown");

  if (head.pan && head.tilt) {
    const last = trail[trail.length - 1];
    if (!last || last[0] !== head.pan.deg || last[1] !== head.tilt.deg) trail.push([head.pan.deg, head.tilt.deg]);
    while (trail.length > 60) trail.shift();
  }
  drawLimits(head);
  // while a calibration run holds the head, moves would be refused (409): say so instead; HALT stays
  const leased = head.leased_by ? "1" : "0";
  document.querySelectorAll(".control-card [data-role], .presets-card [data-role]").forEach((e) => {
    e.dataset.busy = leased;
  });
  applyRole(document.querySelector(".side-col"));
  applyRole(document.querySelector(".presets-card"));
  const ch = $("jog-channel");
  if (head.leased_by) ch.textContent = `held by calibration run ${head.leased_by}`;
  else if (ch.textContent.startsWith("held by")) ch.textContent = "";
}

function drawLimits(head) {
  const plot = $("limits-plot");
  svg.clear(plot);
  const lim = limitsDeg(head);
  const [pl, tl] = lim || [[-180, 180], [-90, 90]];
  const padP = (pl[1] - pl[0]) * 0.06, padT = (tl[1] - tl[0]) * 0.1;
  const a = svg.axes(plot, { xDomain: [pl[0] - padP, pl[1] + padP], yDomain: [tl[0] - padT, tl[1] + padT],
    xLabel: "pan (°)", yLabel: "tilt (°)", margin: { l: 40, b: 28, t: 6, r: 8 } });
  if (lim) svg.el("rect", { x: a.x(pl[0]), y: a.y(tl[1]), width: a.x(pl[1]) - a.x(pl[0]), height: a.y(tl[0]) - a.y(tl[1]), class: "limits" }, plot);
  else svg.el("text", { x: a.plot[2] - 6, y: a.plot[1] + 14, "text-anchor": "end", text: "limits unknown" }, plot);
  const placed = [];   // the head's own dot first: a label never hides where the head is
  if (head.pan && head.tilt) placed.push({ x: a.x(head.pan.deg) - 6, y: a.y(head.tilt.deg) - 6, w: 12, h: 12 });
  for (const p of presets) {
    const x = a.x(p.pan.deg), y = a.y(p.tilt.deg);
    const mark = svg.el("path", { d: `M${x} ${y - 4}L${x + 4} ${y}L${x} ${y + 4}L${x - 4} ${y}Z`, class: "preset" }, plot);
    svg.el("title", { text: p.name }, mark);
    const t = svg.el("text", { text: p.name, class: "preset-label" }, plot);
    const size = t.getBBox();   // 0 x 0 while the view is hidden: then an estimate from the length
    const label = placeLabel(size.width || p.name.length * 6.2, size.height || 13, x, y, placed, a.plot);
    if (!label) { t.remove(); continue; }
    t.setAttribute("x", label.x);
    t.setAttribute("y", label.y + label.h * 0.75);   // the baseline: ~3/4 down the line box
  }
  if (trail.length > 1) {
    svg.el("polyline", { points: trail.map(([p, t]) => `${a.x(p)},${a.y(t)}`).join(" "), fill: "none", stroke: "#fbbf2466", "stroke-width": 1 }, plot);
  }
  const tgt = state.lastTarget.get(head.id);
  if (tgt && head.moving) svg.el("circle", { cx: a.x(tgt.pan.deg), cy: a.y(tgt.tilt.deg), r: 7, class: "target" }, plot);
  if (head.pan && head.tilt) {
    const x = a.x(head.pan.deg), y = a.y(head.tilt.deg);
    svg.el("line", { x1: x, x2: x, y1: a.plot[1], y2: a.plot[3], stroke: "#fbbf2440" }, plot);
    svg.el("line", { x1: a.plot[0], x2: a.plot[2], y1: y, y2: y, stroke: "#fbbf2440" }, plot);
    svg.el("circle", { cx: x, cy: y, r: 5, class: "pos", id: "limits-pos" }, plot);
  }
}

/** A free spot for a w x hgt label beside the mark at (x, y): right, left, above or below it, clear of
 *  the labels already placed and inside the plot; null when none is (the mark keeps its tooltip). */
function placeLabel(w, hgt, x, y, placed, [x0, y0, x1, y1]) {
  w += 2;
  const tries = [[x + 6, y - hgt / 2], [x - 6 - w, y - hgt / 2], [x - w / 2, y - 5 - hgt], [x - w / 2, y + 5]];
  for (const [lx, ly] of tries) {
    const box = { x: lx, y: ly, w, h: hgt };
    const inside = lx >= x0 && ly >= y0 - 6 && lx + w <= x1 + 8 && ly + hgt <= y1;
    const clear = placed.every((b) => lx + w <= b.x || b.x + b.w <= lx || ly + hgt <= b.y || b.y + b.h <= ly);
    if (inside && clear) { placed.push(box); return box; }
  }
  return null;
}

// -- jog -----------------------------------------------------------------------------------

/** The sign of a step change that turns the view right (pan) or up (tilt): the service's
 *  view_signs; +1 while a service does not say. */
export function viewSign(head, axis) {
  const s = head && head.view_signs && head.view_signs[axis];
  return s === -1 ? -1 : 1;
}

class Jog {
  constructor() {
    this.vec = [0, 0];
    this.timer = null;
    this.ws = null;
    this.wsHead = null;
    this.mode = "ws";          // "ws" or "velocity" after the socket failed
    this.inflight = false;
    this.pending = false;
    this.failedAt = 0;
    this.lastError = 0;
  }

  speed() { return parseFloat($("jog-speed").value) || 0.35; }

  channel(text) { $("jog-channel").textContent = text; }

  openSocket(headId) {
    if (this.ws && this.wsHead === headId && this.ws.readyState <= 1) return this.ws;
    this.closeSocket();
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    // no credential in the URL: the token goes in the messages, inside the socket (proxies log URLs)
    const ws = new WebSocket(`${proto}//${location.host}${BASE}/heads/${encodeURIComponent(headId)}/jog`);
    this.ws = ws; this.wsHead = headId;
    let opened = false;
    const failTimer = setTimeout(() => {
      if (opened || this.ws !== ws) return;
      this.closeSocket();
      this.fallback("the jog socket did not open");
    }, 1500);
    ws.onopen = () => { opened = true; clearTimeout(failTimer); this.channel("via WebSocket"); this.send(); };
    ws.onmessage = (m) => {
      let msg; try { msg = JSON.parse(m.data); } catch (_) { return; }
      if (msg && (msg.detail || msg.error)) this.complain(msg.detail || msg.error);
    };
    ws.onerror = () => { /* onclose follows and decides */ };
    ws.onclose = (ev) => {
      clearTimeout(failTimer);
      if (this.ws !== ws) return;   // replaced or closed by us
      this.ws = null;
      // refused (auth, unknown head): POST would be refused too, so say why and stop
      if (ev.code >= 4000 || ev.code === 1008) { this.complain(ev.reason || `jog refused (${ev.code})`); return; }
      // lost mid-jog or never opened: keep the operator in control over POST velocity
      if (!opened || this.active()) this.fallback(opened ? "the jog socket closed" : "the jog socket failed");
    };
    return ws;
  }

  closeSocket() {
    const ws = this.ws;
    this.ws = null; this.wsHead = null;
    if (ws) { try { ws.close(); } catch (_) { /* closing anyway */ } }
  }

  complain(text) {
    const now = Date.now();
    if (now - this.lastError > 2000) toast(text, "error", "jog refused");
    this.lastError = now;
  }

  fallback(why) {
    if (this.mode === "velocity") return;
    this.mode = "velocity";
    this.failedAt = Date.now();
    this.channel("via POST velocity (" + why + ")");
    if (this.active()) this.send();
  }

  active() { return this.vec[0] !== 0 || this.vec[1] !== 0; }

  set(pan, tilt) {
    const head = selectedHead();
    if (!head || !may("operator")) return;
    const was = this.active();
    this.vec = [pan, tilt];
    if (this.active()) {
      // a new jog tries the socket again once a failure is old news
      if (!was && this.mode === "velocity" && Date.now() - this.failedAt > 30000) this.mode = "ws";
      if (this.mode === "ws") this.openSocket(head.id);
      this.send();
      if (!this.timer) this.timer = setInterval(() => this.send(), KEEPALIVE_MS);
    } else if (was) {
      clearInterval(this.timer); this.timer = null;
      this.send();   // one explicit stop; the service also stops when keep-alives end
    }
    document.querySelectorAll("#jog-pad [data-jog]").forEach((b) => {
      const [p, t] = b.dataset.jog.split(",").map(Number);
      b.classList.toggle("active", this.active() && ((p && p === pan) || (t && t === tilt)));
    });
  }

  send() {
    const head = selectedHead();
    if (!head) return;
    // this.vec is what the operator asked for (right, up) as seen in the image; the unit's steps may run the other way
    const pan = this.vec[0] * viewSign(head, "pan"), tilt = this.vec[1] * viewSign(head, "tilt"), speed = this.speed();
    if (this.mode === "ws") {
      const ws = this.ws;
      if (ws && ws.readyState === WebSocket.OPEN) {
        const msg = { pan, tilt, speed };
        const token = getToken();
        if (token) msg.token = token;
        ws.send(JSON.stringify(msg));
      }
      return;
    }
    if (this.inflight) { this.pending = true; return; }   // the latest vector goes out when this one is done
    this.pending = false;
    const max = head.max_speed_deg_s || 40;   // the service's full-stick jog rate
    this.inflight = true;
    api(`/heads/${encodeURIComponent(head.id)}/velocity`, {
      method: "POST", timeout: 2000,
      body: { pan_deg_s: pan * speed * max, tilt_deg_s: tilt * speed * max, timeout_s: 0.5 },
    }).catch((e) => { if (this.active()) this.complain(e.detail || e.message); })
      .finally(() => { this.inflight = false; if (this.pending) this.send(); });
  }

  release() { this.set(0, 0); }
}

export const jog = new Jog();

function setupJog() {
  const held = new Set();
  const vecFromKeys = () => [
    (held.has("ArrowRight") ? 1 : 0) - (held.has("ArrowLeft") ? 1 : 0),
    (held.has("ArrowUp") ? 1 : 0) - (held.has("ArrowDown") ? 1 : 0),
  ];
  document.querySelectorAll("#jog-pad [data-jog]").forEach((b) => {
    const [p, t] = b.dataset.jog.split(",").map(Number);
    if (!p && !t) { b.addEventListener("click", () => { jog.release(); halt(); }); return; }
    b.addEventListener("pointerdown", (e) => { e.preventDefault(); b.setPointerCapture(e.pointerId); jog.set(p, t); });
    for (const ev of ["pointerup", "pointercancel", "lostpointercapture", "blur"]) b.addEventListener(ev, () => jog.release());
    // Enter and Space held on a focused arrow jog as a held pointer does (a click would be one tap of nothing)
    b.addEventListener("keydown", (e) => {
      if (e.key !== "Enter" && e.key !== " ") return;
      e.preventDefault();
      if (!e.repeat) jog.set(p, t);
    });
    b.addEventListener("keyup", (e) => { if (e.key === "Enter" || e.key === " ") { e.preventDefault(); jog.release(); } });
  });
  // picking a speed leaves the focus on the select, whose own arrow keys would change the speed, not jog
  $("jog-speed").addEventListener("change", () => $("jog-pad").focus({ preventScroll: true }));
  const typing = (e) => e.target && (["INPUT", "SELECT", "TEXTAREA"].includes(e.target.tagName) || e.target.isContentEditable);
  document.addEventListener("keydown", (e) => {
    if (e.key === "Escape") { jog.release(); halt(); return; }
    if (!e.key.startsWith("Arrow") || typing(e) || state.tab !== "operate" || document.querySelector("dialog[open]")) return;
    e.preventDefault();
    if (e.repeat) return;
    held.add(e.key);
    jog.set(...vecFromKeys());
  });
  document.addEventListener("keyup", (e) => {
    if (!held.delete(e.key)) return;
    jog.set(...vecFromKeys());
  });
  window.addEventListener("blur", () => { held.clear(); jog.release(); });
  bus.on("select", () => { jog.release(); jog.closeSocket(); jog.mode = "ws"; jog.failedAt = 0; jog.channel(""); });
}

// -- commands ------------------------------------------------------------------------------

export async function halt() {
  const head = selectedHead();
  if (!head) return;
  if (!may("operator")) {   // the service refuses a viewer's halt (docs/architecture.md, "Who may halt")
    toast(`HALT needs an operator token (you are ${state.role || "not signed in"}): ask an operator to stop the head.`, "warn", "not halted");
    return;
  }
  try {
    await api(`/heads/${encodeURIComponent(head.id)}/halt`, { method: "POST", timeout: 3000 });
    toast(`${head.id} halted`, "warn");
  } catch (e) { showError(e, "halt"); }
}

export async function move(body, what = "move") {
  const head = selectedHead();
  if (!head) return;
  const r = await attempt(what, () => api(`/heads/${encodeURIComponent(head.id)}/move`, { method: "POST", body }));
  if (r && r.target) state.lastTarget.set(head.id, r.target);
  return r;
}

function setupGoto() {
  $("goto-form").addEventListener("submit", (e) => {
    e.preventDefault();
    const unit = $("goto-unit").value, rel = $("goto-relative").checked;
    const pan = $("goto-pan").value, tilt = $("goto-tilt").value;
    const body = {};
    const num = (s) => (unit === "steps" ? parseInt(s, 10) : parseFloat(s));
    // relative: "right" and "up" as seen in the image, whichever way the unit counts its steps
    const head = selectedHead();
    const sign = (axis) => (rel ? viewSign(head, axis) : 1);
    if (pan !== "") body[`pan_${unit}`] = sign("pan") * num(pan);
    if (tilt !== "") body[`tilt_${unit}`] = sign("tilt") * num(tilt);
    if (rel) body.relative = true;
    move(body, "go to");
  });
  $("goto-here").addEventListener("click", () => {
    const head = selectedHead();
    if (!head || !head.pan) return;
    const unit = $("goto-unit").value;
    $("goto-relative").checked = false;
    $("goto-pan").value = unit === "steps" ? head.pan.steps : head.pan.deg.toFixed(2);
    $("goto-tilt").value = unit === "steps" ? head.tilt.steps : head.tilt.deg.toFixed(2);
  });
  // typed targets may be partial in relative mode
  $("goto-relative").addEventListener("change", () => {
    const rel = $("goto-relative").checked;
    $("goto-pan").required = !rel; $("goto-tilt").required = !rel;
    $("goto-pan-name").textContent = rel ? "right" : "pan";
    $("goto-tilt-name").textContent = rel ? "up" : "tilt";
  });
  $("home").addEventListener("click", async () => {
    const head = selectedHead();
    if (!head) return;
    const r = await attempt("home", () => api(`/heads/${encodeURIComponent(head.id)}/home`, { method: "POST" }));
    if (r && r.target) state.lastTarget.set(head.id, r.target);
  });
}

// -- presets -------------------------------------------------------------------------------

export async function loadPresets() {
  const head = selectedHead();
  if (!head) return;
  try {
    presets = await api(`/heads/${encodeURIComponent(head.id)}/presets`);
    if (!Array.isArray(presets)) presets = presets.presets || [];
  } catch (e) { presets = []; if (e.status !== 404) showError(e, "presets"); }
  renderPresets();
  drawLimits(head);
}

function renderPresets() {
  const ul = $("preset-list");
  ul.replaceChildren();
  const id = state.selected && encodeURIComponent(state.selected);
  if (!presets.length) ul.append(h("li", { class: "hint" }, "no presets yet"));
  for (const p of presets) {
    const name = encodeURIComponent(p.name);
    ul.append(h("li", { dataset: { preset: p.name } },
      h("span", { class: "pname", title: p.name }, p.name),
      h("span", { class: "ppos" }, `${deg(p.pan.deg, 1)}°, ${deg(p.tilt.deg, 1)}°`),
      h("button", { class: "small", dataset: { role: "operator" }, title: "go to this preset", "aria-label": `go to preset ${p.name}`, onclick: async () => {
        const r = await attempt("preset", () => api(`/heads/${id}/presets/${name}/goto`, { method: "POST" }));
        if (r && r.target) state.lastTarget.set(state.selected, r.target);
      } }, "Go"),
      h("button", { class: "small ghost", dataset: { role: "operator" }, title: "delete this preset",
        "aria-label": `delete preset ${p.name}`, onclick: () => deletePreset(p) }, "✕")));
  }
  applyRole(ul);
}

/** Delete now, and offer to put it back where it was (its steps) for a while. */
async function deletePreset(p) {
  const head = selectedHead();
  if (!head) return;
  const id = encodeURIComponent(head.id);
  const ok = await attempt("delete preset", () => api(`/heads/${id}/presets/${encodeURIComponent(p.name)}`, { method: "DELETE" }));
  if (ok === undefined) return;
  loadPresets();
  toast(`preset "${p.name}" deleted`, "warn", "", { label: "Undo", run: async () => {
    const r = await attempt("undo delete", () => api(`/heads/${id}/presets`, { method: "POST",
      body: { name: p.name, pan_steps: p.pan.steps, tilt_steps: p.tilt.steps } }));
    if (r !== undefined) { toast(`preset "${p.name}" restored`); loadPresets(); }
  } });
}

const PRESET_NAME_MAX = 64;   // schemas.py PresetIn.name

function presetMessage(text, bad = false) {
  const m = $("preset-message");
  m.textContent = text;
  m.classList.toggle("error", bad);
  $("preset-name").setAttribute("aria-invalid", bad ? "true" : "false");
}

function setupPresets() {
  let replacing = null;   // the existing name the operator was asked about
  const resetAsk = () => { replacing = null; $("preset-save").textContent = "Save here"; };
  $("preset-name").addEventListener("input", () => { resetAsk(); presetMessage(""); });
  bus.on("select", () => { resetAsk(); presetMessage(""); });
  $("preset-form").addEventListener("submit", async (e) => {
    e.preventDefault();
    const head = selectedHead();
    if (!head) return;
    const name = $("preset-name").value.trim();
    if (!name) { presetMessage("Give the preset a name.", true); return; }
    if (name.length > PRESET_NAME_MAX) {
      presetMessage(`A preset name has at most ${PRESET_NAME_MAX} characters; this one has ${name.length}.`, true);
      return;
    }
    const existing = presets.find((p) => p.name === name);
    if (existing && replacing !== name) {
      replacing = name;
      $("preset-save").textContent = "Replace";
      presetMessage(`"${name}" exists (pan ${deg(existing.pan.deg, 1)}°, tilt ${deg(existing.tilt.deg, 1)}°): Replace to move it here, or pick another name.`, true);
      return;
    }
    const r = await attempt("save preset", () => api(`/heads/${encodeURIComponent(head.id)}/presets`, { method: "POST", body: { name } }));
    if (r !== undefined) {
      $("preset-name").value = "";
      resetAsk();
      presetMessage("");
      toast(existing ? `preset "${name}" replaced` : `preset "${name}" saved`);
      loadPresets();
    }
  });
}

export function init() {
  setupJog();
  setupGoto();
  setupPresets();
  $("halt").addEventListener("click", () => { jog.release(); halt(); });
  bus.on("head", (head) => { if (head.id === state.selected) renderHead(head); });
  bus.on("select", () => { trail.length = 0; presets = []; loadPresets(); });
}
