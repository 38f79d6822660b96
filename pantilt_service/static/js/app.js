// Bootstrap: access (token, role), the head list, the event stream, tabs.

import { api, events, getToken, setToken, onUnauthorized, showError, toast } from "./api.js";
import { state, bus, $, h, deg, applyRole, selectedHead } from "./state.js";
import * as control from "./control.js";
import * as camera from "./camera.js";
import * as calibration from "./calibration.js";
import * as diagnostics from "./diagnostics.js";
import { FLEET_KEYS, fleetTags, fleetMode } from "./fleet.js";
import * as handoff from "./handoff.js";
import * as verification from "./verification.js";
import * as registration from "./registration.js";
import * as track from "./track.js";

const STATE_KEYS = ["connected", "move_status", "moving", "pan", "tilt", "position_source", "error", "time",
  "leased_by", "calibration", "limits", "protocol", "health", "reconnects", "verification", "view_signs", ...FLEET_KEYS];
let stream = null;
let lastUpdate = new Map();
let started = false;

// -- access --------------------------------------------------------------------------------

function askToken(reason) {
  const dlg = $("token-dialog");
  if (dlg.open) return;
  $("token-reason").textContent = reason;
  $("token-input").value = getToken();
  dlg.showModal();
  $("token-input").focus();
}

function setupToken() {
  $("token-form").addEventListener("submit", () => {
    setToken($("token-input").value.trim());
    restart();
  });
  $("token-clear").addEventListener("click", () => {
    setToken("");
    $("token-dialog").close();
    restart();
  });
  $("token-button").addEventListener("click", () => askToken(state.authRequired
    ? "This service requires a token. Enter one to act with its role."
    : "This service is open on loopback; a token is not needed."));
  let shown = 0;
  onUnauthorized(() => {
    if (Date.now() - shown < 1000) return;
    shown = Date.now();
    state.role = null;
    renderRole();
    askToken(getToken() ? "The service did not accept this token. Enter another." : "This service requires a token.");
  });
}

async function loadRole() {
  try {
    const w = await api("/whoami");
    state.role = w.role || null;
    state.authRequired = !!w.auth_required;
    if (w.fleet) fleetMode();
  } catch (e) {
    state.role = null;
    if (e.status === 401) state.authRequired = true;
    else showError(e, "whoami");
  }
  renderRole();
}

function renderRole() {
  const badge = $("role-badge");
  badge.textContent = state.role || "signed out";
  badge.className = "role-badge " + (state.role || "");
  const may = { viewer: "You may watch. Moving and HALT need an operator token: a viewer can't stop a head, so a viewer token handed round can't keep one halted.",
    operator: "You may move, point and keep presets; calibrating needs an admin token.",
    admin: "You may do everything." };
  $("role-hint").textContent = state.role ? may[state.role] || "" : "Sign in with a token to see the heads.";
  // a token the service refused is not a sign-in: the button and the status say so
  const refused = !!getToken() && !state.role && state.authRequired;
  const button = $("token-button");
  button.textContent = !getToken() ? "Token" : refused ? "Token refused" : "Token ✓";
  button.classList.toggle("refused", refused);
  if (refused || (state.authRequired && !getToken())) {
    if (stream) { stream.close(); stream = null; }
    const st = $("service-state");
    st.textContent = refused ? "token refused" : "signed out";
    st.className = "service-state bad";
  }
  applyRole();
}

// -- heads ---------------------------------------------------------------------------------

/** Degrees from steps as the service computes them: active calibration, else nominal resolution. */
function degFromSteps(head, axis, steps) {
  const cal = state.calibration;
  if (cal && head.id === state.selected && cal[axis] && head.calibration && cal.id === head.calibration) {
    return ((cal[axis].scale * steps + (cal[axis].offset || 0)) * 180) / Math.PI;
  }
  const r = head.limits && head.limits.resolution_deg;
  if (r && r[axis]) return steps * r[axis];
  const p = head[axis];
  return p && p.steps ? (steps * p.deg) / p.steps : steps;
}

function stepsPair(head, pair) {
  if (!Array.isArray(pair) || pair[0] === null || pair[0] === undefined) return null;
  return { pan: { steps: pair[0], deg: degFromSteps(head, "pan", pair[0]) },
    tilt: { steps: pair[1], deg: degFromSteps(head, "tilt", pair[1]) } };
}

function mergeHead(id, fields) {
  const prev = state.heads.get(id) || { id };
  if (!("pan" in fields) && Number.isFinite(fields.pan_steps)) {
    fields = Object.assign({}, fields, { pan: { steps: fields.pan_steps, deg: degFromSteps(prev, "pan", fields.pan_steps) } });
  }
  if (!("tilt" in fields) && Number.isFinite(fields.tilt_steps)) {
    fields = Object.assign({}, fields, { tilt: { steps: fields.tilt_steps, deg: degFromSteps(prev, "tilt", fields.tilt_steps) } });
  }
  const next = Object.assign({}, prev);
  for (const k of STATE_KEYS) if (k in fields) next[k] = fields[k];
  for (const k of Object.keys(fields)) if (!(k in next) && k !== "type" && k !== "head") next[k] = fields[k];
  if ("move_status" in fields && !("moving" in fields)) next.moving = fields.move_status === "MOVING";
  state.heads.set(id, next);
  lastUpdate.set(id, performance.now());
  if (prev.calibration !== next.calibration && id === state.selected) loadCalibration();
  renderHeadItem(next);
  bus.emit("head", next);
  return next;
}

async function loadHeads() {
  let list;
  try { list = await api("/heads"); } catch (e) { if (e.status !== 401) showError(e, "heads"); return false; }
  if (!Array.isArray(list)) list = list.heads || [];
  const ul = $("head-list");
  ul.replaceChildren();
  state.heads.clear();
  for (const head of list) {
    state.heads.set(head.id, head);
    // a button to the keyboard too: Tab reaches it, Enter or Space selects it
    ul.append(h("li", { class: "head-item", id: `head-${head.id}`, dataset: { head: head.id }, tabindex: "0", role: "button",
      onclick: () => select(head.id),
      onkeydown: (e) => { if (e.key === "Enter" || e.key === " ") { e.preventDefault(); select(head.id); } } }));
    renderHeadItem(head);
  }
  if (!list.length) ul.append(h("li", { class: "hint" }, "no heads configured"));
  const want = new URLSearchParams(location.search).get("head") || sessionStorage.getItem("pantilt.head");
  const first = state.heads.has(want) ? want : list.length ? list[0].id : null;
  if (first) select(first, true);
  return true;
}

function renderHeadItem(head) {
  const li = document.getElementById(`head-${head.id}`);
  if (!li) return;
  const up = head.connected !== false;
  const ms = head.connected === false ? "OFFLINE" : head.move_status || (head.moving ? "MOVING" : "IDLE");
  li.classList.toggle("selected", head.id === state.selected);
  li.setAttribute("aria-pressed", head.id === state.selected ? "true" : "false");
  li.setAttribute("aria-label", `${head.id}${head.id === state.selected ? ", selected" : ""}: ${up ? "link up" : "link down"}, ${ms}`);
  const v = head.verification;
  li.classList.toggle("drifted", !!v && v.verdict === "drifted");
  li.replaceChildren(
    h("div", { class: "name" }, h("span", { class: "dot " + (up ? "up" : "down"), title: up ? "link up" : "link down" }, up ? "" : "✕"), head.id,
      head.id === state.selected ? h("span", { class: "sel-mark", "aria-hidden": "true" }, "◂") : null,
      h("span", { class: "proto" }, head.protocol || "")),
    h("div", { class: "pos" }, head.pan ? `pan ${deg(head.pan.deg)}°  tilt ${deg(head.tilt.deg)}°` : "position unknown"),
    h("div", { class: "tags" },
      h("span", { class: "pill " + (head.connected === false ? "UNKNOWN" : ms) }, ms),
      head.calibration ? h("span", { class: "pill ok", title: "active calibration" }, head.calibration) : h("span", { class: "pill" }, "uncalibrated"),
      head.leased_by ? h("span", { class: "pill warn", title: "a calibration run holds this head" }, head.leased_by) : null,
      v && v.verdict === "drifted" ? h("span", { class: "pill warn", title: v.message || "the last verification says drifted" },
        `drifted ${Number.isFinite(v.median_px) ? v.median_px.toFixed(1) + " px" : ""}`) : null,
      ...fleetTags(head)));
}

async function loadCalibration() {
  const head = selectedHead();
  state.calibration = null;
  if (head && head.calibration && !state.fleet) {   // the fleet front keeps none: they stay on the hosts
    try {
      const cal = await api(`/heads/${encodeURIComponent(head.id)}/calibration`);
      state.calibration = Object.assign({ id: head.calibration }, cal);
    } catch (e) { if (e.status !== 404) showError(e, "calibration"); }
  }
  bus.emit("calibration", state.calibration);
}

async function select(id, initial = false) {
  if (state.selected === id && !initial) return;
  state.selected = id;
  sessionStorage.setItem("pantilt.head", id);
  for (const head of state.heads.values()) renderHeadItem(head);
  await loadCalibration();
  bus.emit("select", id);
  const head = selectedHead();
  if (head) bus.emit("head", head);
}

async function refreshHead(id) {
  try {
    const head = await api(`/heads/${encodeURIComponent(id)}`, { timeout: 3000 });
    mergeHead(id, head);
  } catch (e) { /* the stream or the next poll will tell */ }
}

// -- events --------------------------------------------------------------------------------

function onEvent(ev) {
  bus.emit("event", ev);
  if (ev.replayed) return;            // history for the event log, not the state now
  if (ev.type === "gap") {            // events were missed (e.g. the service restarted): re-read every head
    for (const id of state.heads.keys()) refreshHead(id);
    return;
  }
  const id = ev.head;
  if (!id || !state.heads.has(id)) return;
  if (ev.type === "state") {
    mergeHead(id, ev.state && typeof ev.state === "object" ? ev.state : ev);
  } else if (ev.type === "link_down") {
    mergeHead(id, { connected: false, error: ev.error || ev.detail || state.heads.get(id).error });
  } else if (ev.type === "link_up") {
    mergeHead(id, { connected: true });
  } else if (ev.type === "move_started") {
    const tgt = ev.target || stepsPair(state.heads.get(id), ev.target_steps);
    if (tgt) state.lastTarget.set(id, tgt);
    mergeHead(id, { moving: true, move_status: "MOVING" });
  } else if (ev.type === "move_completed" || ev.type === "move_aborted") {
    refreshHead(id);
  } else if (ev.type === "verification" || ev.type === "recalibration") {
    refreshHead(id);
  } else if (ev.type === "calibration") {
    const inner = ev.event;
    if (inner === "activated" || (inner && inner.type === "finished") || ev.state === "succeeded") refreshHead(id);
    else if (inner && inner.type === "started") refreshHead(id);
  }
}

function openStream() {
  if (stream) stream.close();
  const st = $("service-state");
  // the recent history fills the event log; on a reconnect EventSource's Last-Event-ID gets what was missed
  stream = events("/events?replay=50", onEvent, (ok) => {
    st.textContent = ok ? "live" : "reconnecting…";
    st.className = "service-state " + (ok ? "ok" : "bad");
  });
}

// -- tabs ----------------------------------------------------------------------------------

function setTab(tab) {
  state.tab = tab;
  document.querySelectorAll("#tabs [data-tab]").forEach((b) => {
    const on = b.dataset.tab === tab;
    b.classList.toggle("active", on);
    b.setAttribute("aria-selected", on ? "true" : "false");
    b.tabIndex = on ? 0 : -1;   // one tab stop for the tab list; the arrow keys move along it
  });
  document.querySelectorAll(".view").forEach((v) => { v.classList.toggle("active", v.id === `view-${tab}`); v.hidden = v.id !== `view-${tab}`; });
  if (location.hash !== "#" + tab) history.replaceState(null, "", "#" + tab);
  bus.emit("tab", tab);
}

// -- start ---------------------------------------------------------------------------------

async function restart() {
  await loadRole();
  const ok = await loadHeads();
  if (ok) openStream();
  applyRole();
}

function start() {
  if (started) return;
  started = true;
  setupToken();
  control.init();
  camera.init();
  calibration.init();
  diagnostics.init();
  handoff.init();
  verification.init();
  registration.init();
  track.init();
  document.querySelectorAll("#tabs [data-tab]").forEach((b) => b.addEventListener("click", () => setTab(b.dataset.tab)));
  $("tabs").addEventListener("keydown", (e) => {
    if (e.key !== "ArrowLeft" && e.key !== "ArrowRight") return;
    e.preventDefault();
    e.stopPropagation();   // not a jog
    const tabs = [...document.querySelectorAll("#tabs [data-tab]")];
    const i = tabs.findIndex((b) => b.dataset.tab === state.tab);
    const next = tabs[(i + (e.key === "ArrowRight" ? 1 : tabs.length - 1)) % tabs.length];
    setTab(next.dataset.tab);
    next.focus();
  });
  window.addEventListener("hashchange", () => {
    const t = location.hash.slice(1);
    if (["operate", "calibration", "diagnostics"].includes(t) && t !== state.tab) setTab(t);
  });
  const initialTab = location.hash.slice(1);
  setTab(["operate", "calibration", "diagnostics"].includes(initialTab) ? initialTab : "operate");
  bus.on("refresh-head", () => { if (state.selected) refreshHead(state.selected); });
  // backstop for the event stream: keep the selected head fresh, the others now and then
  setInterval(() => {
    const id = state.selected;
    if (id && performance.now() - (lastUpdate.get(id) || 0) > 900) refreshHead(id);
  }, 500);
  setInterval(() => {
    for (const id of state.heads.keys()) if (id !== state.selected && performance.now() - (lastUpdate.get(id) || 0) > 4000) refreshHead(id);
  }, 5000);
  window.addEventListener("error", (e) => toast(String(e.message), "error", "dashboard error"));
  restart();
}

start();
