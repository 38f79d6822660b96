// Re-register: re-tie heads that were moved to the board as it lies now (POST /registrations), several
// heads at once; each head's run followed like a calibration run (events, with a slow poll behind them)
// and its outcome shown: how far the base moved, the fit, or why the head was refused or failed.
// On the fleet front (heads <site>:<head> of several hosts) the same card sits on the Operate view: the
// front splits the heads per site, each head shows the world frame its published calibration is in
// (heads of one frame share a world), and a run is followed by its host's events alone (the front
// holds no runs to poll).

import { api, attempt, toast } from "./api.js";
import { state, bus, $, h, may, applyRole } from "./state.js";

const enc = encodeURIComponent;
const FINAL = new Set(["succeeded", "failed", "cancelled", "interrupted"]);
const STATIONS = [3, 4, 5, 6];
const picked = new Set();       // head ids ticked
let rows = new Map();           // head id -> {head, run, state, progress, error, detail, result, activated}
let poll = null;
let headsKey = "";

// -- layout ----------------------------------------------------------------------------------

function build() {
  const card = $("register-card");
  card.replaceChildren(
    h("div", { class: "card-head" },
      h("h3", {}, "Re-register ", h("span", { class: "muted" }, "moved heads")),
      h("div", { class: "register-tools" },
        h("select", { id: "register-stations", dataset: { role: "admin" }, title: "stations per head (3 to 6)" },
          ...STATIONS.map((n) => h("option", { value: n, selected: n === 4 }, `${n} stations`))),
        h("label", { class: "inline", title: "make each new calibration the active one when its run succeeds" },
          h("input", { type: "checkbox", id: "register-activate", checked: true, dataset: { role: "admin" } }), "activate"),
        h("button", { id: "register-start", dataset: { role: "admin" }, onclick: start }, "Re-register"))),
    h("p", { class: "hint" }, "Keeps each head's lens, step maps and camera mount, and re-estimates where its base stands " +
      "from a few views of the board. Point each head at the board first."),
    h("div", { class: "register-heads", id: "register-heads" }),
    h("table", { class: "table", id: "register-table", hidden: true },
      h("thead", {}, h("tr", {}, ...["head", "run", "state", "progress", "base moved", "rms px", "stations", "outcome"]
        .map((t) => h("th", {}, t)))),
      h("tbody")));
  renderHeads();
}

function renderHeads() {
  const box = $("register-heads");
  const heads = [...state.heads.values()];
  const admin = may("admin");
  box.replaceChildren(...heads.map((head) => {
    const ok = !!head.calibration;
    if (!ok) picked.delete(head.id);
    const input = h("input", { type: "checkbox", value: head.id, checked: picked.has(head.id),
      disabled: !ok || !admin, onchange: (e) => { if (e.target.checked) picked.add(head.id); else picked.delete(head.id); renderStart(); } });
    return h("label", { class: "inline register-head" + (ok ? "" : " off"), dataset: { head: head.id },
      title: ok ? `active calibration ${head.calibration}` : admin ? "uncalibrated: calibrate it first" : `needs the admin role (you are ${state.role || "not signed in"})` },
    input, head.id, h("span", { class: "muted" }, ok ? ` ${head.calibration}` : " uncalibrated"),
    head.world ? h("span", { class: "pill world", title: "the world frame its host publishes with its calibration" }, head.world) : null);
  }));
  if (!heads.length) box.append(h("span", { class: "hint" }, "no heads"));
  const worlds = new Map();
  for (const head of heads) if (head.world) worlds.set(head.world, [...(worlds.get(head.world) || []), head.id]);
  if (worlds.size) {
    box.append(h("p", { class: "hint register-worlds", id: "register-worlds" }, "one world: ",
      ...[...worlds].map(([w, ids], i) => h("span", { dataset: { world: w } }, i ? " · " : "", h("b", {}, w), ` ${ids.join(", ")}`))));
  }
  renderStart();
}

function busy() { return [...rows.values()].some((r) => r.run && !FINAL.has(r.state)); }

function renderStart() {
  const b = $("register-start");
  b.dataset.busy = busy() || !picked.size ? "1" : "0";
  applyRole($("register-card").querySelector(".register-tools"));
  if (may("admin") && !picked.size) b.title = "tick the heads to re-register";
}

function movedText(reg) {
  if (!reg || !Number.isFinite(reg.moved_deg)) return "—";
  return `${reg.moved_deg.toFixed(3)}° · ${(reg.moved_m * 1000).toFixed(1)} mm`;
}

function renderRows() {
  const table = $("register-table");
  table.hidden = rows.size === 0;
  const tbody = table.querySelector("tbody");
  tbody.replaceChildren(...[...rows.values()].map((r) => {
    const reg = r.result && r.result.registration;
    const pct = Math.round((r.progress || 0) * 100);
    let outcome = "";
    if (r.error) outcome = r.error;
    else if (r.state === "succeeded") outcome = `${r.calibration || ""}${r.activated ? " (active)" : " (stored, not activated)"}`;
    const title = reg ? `σ of the base position ${stdMm(reg.T_base_world_t_std)} mm; ${reg.corners} corners; ` +
      `${reg.outliers ?? 0} outliers; spread of the per-station estimates ${svgFmt(reg.start_spread_deg)}°` : "";
    return h("tr", { dataset: { head: r.head, state: r.state || "" }, class: r.error ? "notice" : "" },
      h("td", {}, r.head),
      h("td", {}, r.run || "—"),
      h("td", {}, h("span", { class: "pill " + (r.state || "bad") }, r.state || "refused")),
      h("td", {}, r.run ? h("div", { class: "progress small" }, h("div", { class: "bar", style: `width:${pct}%` }), h("span", {}, `${pct} %`)) : "—"),
      h("td", { class: "num moved", title }, movedText(reg)),
      h("td", { class: "num" }, reg && Number.isFinite(reg.rms_px) ? reg.rms_px.toFixed(3) : "—"),
      h("td", { class: "num" }, reg && Array.isArray(reg.stations) ? String(reg.stations.length) : "—"),
      h("td", { class: "outcome" + (r.error ? " error" : "") }, outcome));
  }));
  renderStart();
}

function stdMm(t) { return Array.isArray(t) ? (Math.hypot(...t) * 1000).toFixed(2) : "?"; }
function svgFmt(x) { return Number.isFinite(x) ? x.toFixed(3) : "?"; }

// -- actions ---------------------------------------------------------------------------------

async function start() {
  const heads = [...picked].filter((id) => state.heads.has(id));
  if (!heads.length) return;
  const body = { heads, stations: parseInt($("register-stations").value, 10), activate: $("register-activate").checked };
  const r = await attempt("registration", () => api("/registrations", { method: "POST", body }));
  if (!r || !Array.isArray(r.heads)) return;
  rows = new Map();
  for (const p of r.heads) {
    const run = p.run || {};
    rows.set(p.head, { head: p.head, run: run.id || null, state: p.accepted ? run.state || "queued" : null,
      progress: run.progress || 0, error: p.accepted ? null : `${p.error || "refused"}: ${p.detail || ""}`,
      activated: body.activate });
  }
  const n = r.heads.filter((p) => p.accepted).length;
  toast(`registration started on ${n} of ${r.heads.length} head${r.heads.length === 1 ? "" : "s"}`, n ? "info" : "error");
  renderRows();
  clearInterval(poll);
  poll = setInterval(refresh, 2000);
}

async function refresh() {
  if (state.fleet) { clearInterval(poll); poll = null; return; }   // the runs are on the hosts: their events tell
  const live = [...rows.values()].filter((r) => r.run && (!FINAL.has(r.state) || (r.state === "succeeded" && !r.result)));
  if (!live.length) { clearInterval(poll); poll = null; return; }
  await Promise.all(live.map(async (r) => {
    try { update(r, await api(`/calibrations/${enc(r.run)}`)); } catch (e) { if (e.status === 404) update(r, { state: "failed", error: e.detail }); }
  }));
  renderRows();
}

function update(r, x) {
  if (x.state && !FINAL.has(r.state)) r.state = x.state;          // a final state stays
  if (Number.isFinite(x.progress)) r.progress = Math.max(r.progress || 0, x.progress);
  if (x.error && r.state !== "succeeded") r.error = x.error;
  if (x.calibration) r.calibration = x.calibration;
  if (x.result) r.result = x.result;
  if (typeof x.activated === "boolean") r.activated = x.activated;
  if (r.state === "succeeded") r.progress = 1;
}

function onEvent(ev) {
  if (ev.type !== "calibration" || !ev.run) return;
  const r = [...rows.values()].find((x) => x.run === ev.run);
  if (!r) return;
  const inner = ev.event && typeof ev.event === "object" ? ev.event : ev;
  if (inner.type === "started") update(r, { state: "running", progress: inner.progress });
  else if (inner.type === "finished") {
    update(r, inner);
    if (inner.state === "succeeded") refresh();                   // the result (its registration record)
    else if (inner.state) toast(`${r.head}: registration ${inner.state}${inner.error ? ": " + inner.error : ""}`, "error");
  } else update(r, { progress: inner.progress, state: r.state === "queued" ? "running" : undefined });
  renderRows();
}

// -- wiring ----------------------------------------------------------------------------------

export function init() {
  if (!$("register-card")) return;
  build();
  bus.on("event", onEvent);
  const rerender = () => {
    const key = JSON.stringify([state.role, ...[...state.heads.values()].map((x) => [x.id, x.calibration || null])]);
    if (key !== headsKey) { headsKey = key; renderHeads(); }
  };
  bus.on("head", rerender);
  bus.on("select", (id) => {
    const head = state.heads.get(id);
    if (!picked.size && head && head.calibration) picked.add(id);
    headsKey = ""; rerender();
  });
  bus.on("tab", (tab) => { if (tab === "calibration") { headsKey = ""; rerender(); } });
}
