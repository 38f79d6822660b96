// Minimal SVG plotting: elements, linear scales, axes with "nice" ticks, and the chart
// kinds the dashboard draws (bars, scatter, line + points, frames).

const NS = "http://www.w3.org/2000/svg";

export function el(name, attrs = {}, parent = null) {
  const e = document.createElementNS(NS, name);
  for (const [k, v] of Object.entries(attrs)) {
    if (v === undefined || v === null) continue;
    if (k === "text") e.textContent = v; else e.setAttribute(k, v);
  }
  if (parent) parent.appendChild(e);
  return e;
}

export function clear(svg) { while (svg.firstChild) svg.firstChild.remove(); }

export function viewSize(svg) {
  const vb = svg.viewBox.baseVal;
  return [vb && vb.width ? vb.width : 400, vb && vb.height ? vb.height : 200];
}

export function scale(d0, d1, r0, r1) {
  const span = d1 - d0 || 1;
  const f = (v) => r0 + ((v - d0) / span) * (r1 - r0);
  f.inv = (p) => d0 + ((p - r0) / (r1 - r0)) * span;
  return f;
}

export function niceTicks(lo, hi, n = 5) {
  if (!isFinite(lo) || !isFinite(hi)) return [];
  if (lo > hi) [lo, hi] = [hi, lo];
  if (lo === hi) { lo -= 1; hi += 1; }
  const raw = (hi - lo) / n;
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Math.abs(v) < step * 1e-9 ? 0 : v);
  return out;
}

export function extent(values, pad = 0.05) {
  const v = values.filter((x) => Number.isFinite(x));
  if (!v.length) return [0, 1];
  let lo = Math.min(...v), hi = Math.max(...v);
  if (lo === hi) { const d = Math.abs(lo) * 0.1 || 1; lo -= d; hi += d; }
  const p = (hi - lo) * pad;
  return [lo - p, hi + p];
}

export function fmt(v, digits = 3) {
  if (!Number.isFinite(v)) return "—";
  const a = Math.abs(v);
  if (a !== 0 && (a >= 1e5 || a < 1e-3)) return v.toExponential(2);
  return +v.toFixed(digits) + "";
}

/**
 * Axes frame: returns {x, y, g, plot: [left, top, right, bottom]} with x/y scales.
 * opts: xDomain, yDomain, xLabel, yLabel, margin, equal (same units per pixel on both axes).
 */
export function axes(svg, opts) {
  const [W, H] = viewSize(svg);
  const [bx, by, bw, bh] = opts.box || [0, 0, W, H];
  const m = Object.assign({ l: 46, r: 10, t: 8, b: 30 }, opts.margin || {});
  let [x0, x1] = opts.xDomain, [y0, y1] = opts.yDomain;
  const L = bx + m.l, R = bx + bw - m.r, T = by + m.t, B = by + bh - m.b;
  if (opts.equal) {
    // grow the smaller domain so one unit is the same length on both axes
    const sx = (R - L) / (x1 - x0), sy = (B - T) / (y1 - y0);
    if (sx > sy) { const c = (x0 + x1) / 2, h = (R - L) / sy / 2; x0 = c - h; x1 = c + h; }
    else { const c = (y0 + y1) / 2, h = (B - T) / sx / 2; y0 = c - h; y1 = c + h; }
  }
  const x = scale(x0, x1, L, R), y = scale(y0, y1, B, T);
  const g = el("g", {}, svg);
  for (const t of niceTicks(x0, x1, opts.xTicks || 6)) {
    el("line", { x1: x(t), x2: x(t), y1: T, y2: B, class: "grid" }, g);
    el("text", { x: x(t), y: B + 13, "text-anchor": "middle", text: fmt(t, 4) }, g);
  }
  for (const t of niceTicks(y0, y1, opts.yTicks || 5)) {
    el("line", { x1: L, x2: R, y1: y(t), y2: y(t), class: "grid" }, g);
    el("text", { x: L - 5, y: y(t) + 3.5, "text-anchor": "end", text: fmt(t, 4) }, g);
  }
  el("rect", { x: L, y: T, width: R - L, height: B - T, fill: "none", class: "axis" }, g);
  if (opts.xLabel) el("text", { x: (L + R) / 2, y: by + bh - 3, "text-anchor": "middle", text: opts.xLabel }, g);
  if (opts.yLabel) el("text", { x: bx + 11, y: (T + B) / 2, "text-anchor": "middle", transform: `rotate(-90 ${bx + 11} ${(T + B) / 2})`, text: opts.yLabel }, g);
  return { x, y, g, plot: [L, T, R, B] };
}

export function noData(svg, message = "no data") {
  clear(svg);
  const [W, H] = viewSize(svg);
  el("text", { x: W / 2, y: H / 2, "text-anchor": "middle", text: message }, svg);
}

/** Bar chart of values with labels; classes[i] optional per bar. */
export function barChart(svg, labels, values, { yLabel = "", classes = [], refLine = null } = {}) {
  clear(svg);
  if (!values.length) return noData(svg);
  const hi = Math.max(...values.filter(Number.isFinite), refLine || 0) * 1.1 || 1;
  const a = axes(svg, { xDomain: [0, values.length], yDomain: [0, hi], yLabel, xTicks: 1 });
  // the x "ticks" of a bar chart are the station labels, not numbers
  a.g.querySelectorAll("text").forEach((t) => { if (+t.getAttribute("y") > a.plot[3]) t.remove(); });
  const w = (a.x(1) - a.x(0)) * 0.75;
  const every = Math.ceil(values.length / 20);
  values.forEach((v, i) => {
    const cx = a.x(i + 0.5);
    if (Number.isFinite(v)) {
      const r = el("rect", { x: cx - w / 2, y: a.y(v), width: w, height: Math.max(0, a.y(0) - a.y(v)), class: "bar " + (classes[i] || "") }, svg);
      el("title", { text: `${labels[i]}: ${fmt(v, 4)}` }, r);
    }
    if (i % every === 0) el("text", { x: cx, y: a.plot[3] + 13, "text-anchor": "middle", text: labels[i] }, svg);
  });
  if (refLine !== null) {
    el("line", { x1: a.plot[0], x2: a.plot[2], y1: a.y(refLine), y2: a.y(refLine), class: "fit", "stroke-dasharray": "4 3" }, svg);
    el("text", { x: a.plot[2] - 3, y: a.y(refLine) - 4, "text-anchor": "end", class: "label", text: `all ${fmt(refLine, 3)}` }, svg);
  }
}

/** Scatter of (x, y) points, equal aspect, with an optional ring of radius ring. */
export function scatter(svg, xs, ys, { xLabel = "", yLabel = "", ring = null, equal = true } = {}) {
  clear(svg);
  if (!xs.length) return noData(svg);
  const r = Math.max(...xs.map(Math.abs), ...ys.map(Math.abs), ring || 0) * 1.15 || 1;
  const a = axes(svg, { xDomain: [-r, r], yDomain: [-r, r], xLabel, yLabel, equal });
  const g = el("g", {}, svg);
  xs.forEach((x, i) => el("circle", { cx: a.x(x), cy: a.y(ys[i]), r: 1.8, class: "pt" }, g));
  if (ring) {
    el("ellipse", { cx: a.x(0), cy: a.y(0), rx: Math.abs(a.x(ring) - a.x(0)), ry: Math.abs(a.y(ring) - a.y(0)), class: "ring" }, svg);
    el("text", { x: a.x(0) + 4 + Math.abs(a.x(ring) - a.x(0)) * 0.72, y: a.y(0) - Math.abs(a.y(ring) - a.y(0)) * 0.72 - 4, class: "label", text: `rms ${fmt(ring, 3)}` }, svg);
  }
  return a;
}

/** Points (xs, ys) and an optional line through (lx, ly). */
export function linePlot(svg, xs, ys, { lx = null, ly = null, xLabel = "", yLabel = "", zero = false } = {}) {
  clear(svg);
  if (!xs.length) return noData(svg);
  const yAll = ys.concat(ly || []).concat(zero ? [0] : []);
  const a = axes(svg, { xDomain: extent(xs.concat(lx || [])), yDomain: extent(yAll, 0.12), xLabel, yLabel });
  if (zero) el("line", { x1: a.plot[0], x2: a.plot[2], y1: a.y(0), y2: a.y(0), class: "axis" }, svg);
  if (lx && ly) el("polyline", { points: lx.map((x, i) => `${a.x(x)},${a.y(ly[i])}`).join(" "), class: "fit" }, svg);
  const g = el("g", {}, svg);
  xs.forEach((x, i) => el("circle", { cx: a.x(x), cy: a.y(ys[i]), r: 2.4, class: "pt" }, g));
  return a;
}
