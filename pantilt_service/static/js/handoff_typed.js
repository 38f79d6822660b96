// The hand-off by numbers, where the page has no images to click (the fleet front: camera images stay on
// each host): look at a typed world point (POST /targets/look), or triangulate the pixels where two or more
// heads see the target (typed from their hosts' dashboards or a detector; POST /targets/triangulate), for
// heads `site:head` on any host. The answers go to the hand-off panel's result and plan view (handoff.js).

import { api, attempt, toast } from "./api.js";
import { $, h, may, applyRole } from "./state.js";

const enc = (id) => id.replace(/[^A-Za-z0-9_-]/g, "_");

function num(el) { const v = parseFloat(el.value); return Number.isFinite(v) ? v : null; }

/** The typed tools in `box`; `calibrated()`: the ids that may take part; `show`: {result(r), looked(look)}. */
export function build(box, calibrated, show) {
  const rows = h("div", { class: "typed-heads", id: "typed-heads" });
  const world = ["x", "y", "z"].map((k) => h("input", { id: `typed-world-${k}`, type: "number", step: "0.01", class: "narrow",
    "aria-label": `world ${k} (m)` }));
  box.replaceChildren(
    h("p", { class: "hint" }, "Camera images stay on each host, so here the hand-off takes numbers: a world point " +
      "(metres, the board's frame) for the ticked heads to look at, or the pixels where two or more of them see the target."),
    rows,
    h("div", { class: "row typed-world" },
      h("span", { class: "muted" }, "world point"), ...world.flatMap((e, i) => [h("label", { class: "inline" }, ["x", "y", "z"][i], e)]), "m",
      h("button", { id: "typed-look", type: "button", dataset: { role: "operator" }, onclick: () => look(world, show) }, "Look"),
      h("button", { id: "typed-triangulate", type: "button", class: "secondary", dataset: { role: "viewer" },
        onclick: () => triangulate(world, show) }, "Triangulate pixels")));
  render(rows, calibrated());
  applyRole(box);
  return { refresh: () => { render(rows, calibrated()); applyRole(box); } };
}

function render(rows, ids) {
  const keep = new Map([...rows.querySelectorAll(".typed-head")].map((r) => [r.dataset.head, r]));
  const out = ids.map((id) => keep.get(id) || h("div", { class: "row typed-head", dataset: { head: id } },
    h("label", { class: "inline" }, h("input", { type: "checkbox", class: "typed-use", checked: true, "aria-label": `use ${id}` }), id),
    h("label", { class: "inline" }, "u", h("input", { type: "number", step: "0.1", class: "narrow typed-u", id: `typed-u-${enc(id)}`, "aria-label": `${id} pixel u` })),
    h("label", { class: "inline" }, "v", h("input", { type: "number", step: "0.1", class: "narrow typed-v", id: `typed-v-${enc(id)}`, "aria-label": `${id} pixel v` })),
    h("span", { class: "muted typed-outcome" })));
  rows.replaceChildren(...out);
  if (!ids.length) rows.append(h("span", { class: "hint" }, "no calibrated heads"));
}

function ticked() {
  return [...document.querySelectorAll("#typed-heads .typed-head")].filter((r) => r.querySelector(".typed-use").checked);
}

function outcome(id, text, bad) {
  const row = document.querySelector(`#typed-heads .typed-head[data-head="${CSS.escape(id)}"]`);
  if (!row) return;
  const el = row.querySelector(".typed-outcome");
  el.textContent = text;
  el.classList.toggle("error", !!bad);
}

async function look(world, show) {
  const heads = ticked().map((r) => r.dataset.head);
  const X = world.map(num);
  if (X.some((x) => x === null)) { toast("type the world point's x, y and z in metres", "error", "look"); return; }
  if (!heads.length) { toast("tick the heads that should look", "error", "look"); return; }
  if (!may("operator")) return;
  for (const id of heads) outcome(id, "");
  const r = await attempt("look", () => api("/targets/look", { method: "POST", body: { world: X, heads } }));
  if (!r) return;
  for (const x of r.heads) outcome(x.head, x.accepted ? `turning to pan ${x.pan.steps} · tilt ${x.tilt.steps} steps` : `${x.detail}`, !x.accepted);
  show.looked(r);
}

async function triangulate(world, show) {
  const observations = [];
  for (const row of ticked()) {
    const u = num(row.querySelector(".typed-u")), v = num(row.querySelector(".typed-v"));
    if (u !== null && v !== null) observations.push({ head: row.dataset.head, pixel: [u, v] });
  }
  if (observations.length < 2) { toast("type the pixel (u, v) of the target for two or more ticked heads", "error", "triangulate"); return; }
  const sigma = parseFloat(($("handoff-sigma") || {}).value);
  const body = { observations };
  if (Number.isFinite(sigma) && sigma > 0) body.sigma_px = sigma;
  const r = await attempt("triangulate", () => api("/targets/triangulate", { method: "POST", body }));
  if (!r) return;
  r.world.forEach((x, i) => { world[i].value = x.toFixed(3); });
  r.observations.forEach((o, i) => outcome(o.head, `residual ${r.residuals_px[i].toFixed(2)} px`));
  show.result(r);
}
