// Shared page state and a tiny event bus between the dashboard's modules.

export const state = {
  role: null,              // "viewer" | "operator" | "admin" | null (unknown / no token)
  authRequired: false,
  heads: new Map(),        // id -> the service's head state (GET /heads/{id})
  selected: null,          // selected head id
  calibration: null,       // active calibration (section 4) of the selected head, or null
  lastTarget: new Map(),   // id -> {pan: {steps, deg}, tilt: {...}} of the last accepted move
  tab: "operate",
  fleet: false,            // the page is the fleet front's (`pantilt fleet`): no images, calibrations or runs here
  follow: false,           // "Follow" armed: a click on the camera image starts a track (track.js), not a centring
};

const ROLE_RANK = { viewer: 1, operator: 2, admin: 3 };

export function may(role) { return (ROLE_RANK[state.role] || 0) >= (ROLE_RANK[role] || 99); }

const listeners = new Map();
export const bus = {
  on(name, fn) { (listeners.get(name) || listeners.set(name, []).get(name)).push(fn); },
  emit(name, ...args) { (listeners.get(name) || []).forEach((fn) => { try { fn(...args); } catch (e) { console.warn(name, e); } }); },
};

export function selectedHead() { return state.selected ? state.heads.get(state.selected) : null; }

/** Disable every [data-role] control the current role may not use. */
export function applyRole(root = document) {
  root.querySelectorAll("[data-role]").forEach((e) => {
    const ok = may(e.dataset.role);
    if (e.dataset.title === undefined) e.dataset.title = e.title || "";
    e.disabled = !ok || e.dataset.busy === "1";
    if (!ok) e.title = `needs the ${e.dataset.role} role (you are ${state.role || "not signed in"})`;
    else e.title = e.dataset.title;
  });
}

export function $(id) { return document.getElementById(id); }

export function h(tag, attrs = {}, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") e.className = v;
    else if (k === "text") e.textContent = v;
    else if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(e.dataset, v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children) if (c !== null && c !== undefined) e.append(c instanceof Node ? c : String(c));
  return e;
}

export function deg(x, digits = 2) { return Number.isFinite(x) ? x.toFixed(digits) : "—"; }
