// Small hand-written SVG charts: step/line plots and heatmaps. Everything is built with DOM calls
// (createElementNS, setAttribute, textContent); no markup strings.

const NS = "http://www.w3.org/2000/svg";

/** An SVG element with attributes and optional text. */
export function svgEl(tag, attrs = {}, text = null) {
  const node = document.createElementNS(NS, tag);
  for (const [name, value] of Object.entries(attrs)) {
    if (value !== null && value !== undefined) node.setAttribute(name, String(value));
  }
  if (text !== null) node.textContent = String(text);
  return node;
}

function viewBox(svg) {
  const box = (svg.getAttribute("viewBox") || "0 0 360 240").split(/\s+/).map(Number);
  return { width: box[2], height: box[3] };
}

/** Round tick positions covering [lo, hi]. */
export function ticks(lo, hi, count = 5) {
  if (!(hi > lo)) return [lo];
  const raw = (hi - lo) / Math.max(1, count);
  const mag = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(Number(v.toPrecision(12)));
  return out;
}

function label(v) {
  const a = Math.abs(v);
  if (a !== 0 && (a >= 1e4 || a < 1e-2)) return v.toExponential(1);
  return String(Number(v.toPrecision(3)));
}

function extent(values, pad = 0) {
  let lo = Infinity;
  let hi = -Infinity;
  for (const v of values) {
    if (v === null || !Number.isFinite(v)) continue;
    lo = Math.min(lo, v);
    hi = Math.max(hi, v);
  }
  if (lo === Infinity) return null;
  if (hi === lo) {
    const d = Math.abs(lo) > 0 ? Math.abs(lo) * 0.1 : 1;
    return [lo - d, hi + d];
  }
  const d = (hi - lo) * pad;
  return [lo - d, hi + d];
}

function axes(frame, xDomain, yDomain, xLabel, yLabel, integerX) {
  const { left, top, width, height } = frame;
  const g = svgEl("g", { class: "axes" });
  const sx = (v) => left + ((v - xDomain[0]) / (xDomain[1] - xDomain[0])) * width;
  const sy = (v) => top + height - ((v - yDomain[0]) / (yDomain[1] - yDomain[0])) * height;
  for (const t of ticks(yDomain[0], yDomain[1], 4)) {
    g.append(svgEl("line", { class: "grid", x1: left, x2: left + width, y1: sy(t), y2: sy(t) }));
    g.append(svgEl("text", { class: "tick", x: left - 5, y: sy(t) + 3.5, "text-anchor": "end" }, label(t)));
  }
  let xt = ticks(xDomain[0], xDomain[1], 5);
  if (integerX) xt = xt.filter((t) => Number.isInteger(t));
  for (const t of xt) {
    g.append(svgEl("line", { class: "tick-mark", x1: sx(t), x2: sx(t), y1: top + height, y2: top + height + 4 }));
    g.append(svgEl("text", { class: "tick", x: sx(t), y: top + height + 15, "text-anchor": "middle" }, label(t)));
  }
  g.append(svgEl("rect", { class: "frame", x: left, y: top, width, height, fill: "none" }));
  if (xLabel) g.append(svgEl("text", { class: "axis-label", x: left + width / 2, y: top + height + 31, "text-anchor": "middle" }, xLabel));
  if (yLabel) {
    g.append(
      svgEl(
        "text",
        { class: "axis-label", x: 12, y: top + height / 2, "text-anchor": "middle", transform: `rotate(-90 12 ${top + height / 2})` },
        yLabel,
      ),
    );
  }
  return { g, sx, sy };
}

/**
 * A line chart. series: [{points: [[x, y], ...], color, width, opacity, title, step}].
 * Step series are drawn as "best so far" staircases (horizontal, then vertical).
 */
export function lineChart(svg, { series, xLabel = "", yLabel = "", integerX = false, empty = "no data yet", xMin = null }) {
  const { width: W, height: H } = viewBox(svg);
  const frame = { left: 50, top: 10, width: W - 62, height: H - 52 };
  const xs = [];
  const ys = [];
  for (const s of series) {
    for (const [x, y] of s.points) {
      xs.push(x);
      ys.push(y);
    }
  }
  const xDomain = extent(xMin === null ? xs : [...xs, xMin]);
  const yDomain = extent(ys, 0.06);
  if (!xDomain || !yDomain) {
    svg.replaceChildren(svgEl("text", { class: "empty", x: W / 2, y: H / 2, "text-anchor": "middle" }, empty));
    return 0;
  }
  const { g, sx, sy } = axes(frame, xDomain, yDomain, xLabel, yLabel, integerX);
  const lines = svgEl("g", { class: "series" });
  let drawn = 0;
  for (const s of series) {
    const pts = s.points.filter(([x, y]) => Number.isFinite(x) && Number.isFinite(y));
    if (!pts.length) continue;
    let d = `M${sx(pts[0][0]).toFixed(1)},${sy(pts[0][1]).toFixed(1)}`;
    for (let k = 1; k < pts.length; k += 1) {
      const [x, y] = pts[k];
      d += s.step === false ? `L${sx(x).toFixed(1)},${sy(y).toFixed(1)}` : `H${sx(x).toFixed(1)}V${sy(y).toFixed(1)}`;
    }
    const path = svgEl("path", {
      class: `line ${s.cls || ""}`,
      d,
      fill: "none",
      stroke: s.color || "#2563eb",
      "stroke-width": s.width || 2,
      "stroke-opacity": s.opacity ?? 1,
    });
    if (s.title) path.append(svgEl("title", {}, s.title));
    lines.append(path);
    if (s.markers) {
      for (const [x, y] of pts) lines.append(svgEl("circle", { class: "marker", cx: sx(x), cy: sy(y), r: 2.6, fill: s.color || "#2563eb" }));
    }
    drawn += 1;
  }
  svg.replaceChildren(g, lines);
  return drawn;
}

const VIRIDIS = [
  [68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
  [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37],
];
const BLUES = [[247, 251, 255], [198, 219, 239], [107, 174, 214], [33, 113, 181], [8, 48, 107]];

/** A colour of a named ramp ("viridis" or "blues") at t in [0, 1]. */
export function ramp(name, t) {
  const stops = name === "blues" ? BLUES : VIRIDIS;
  const x = Math.min(1, Math.max(0, Number.isFinite(t) ? t : 0)) * (stops.length - 1);
  const i = Math.min(stops.length - 2, Math.floor(x));
  const f = x - i;
  const c = stops[i].map((v, k) => Math.round(v + f * (stops[i + 1][k] - v)));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}

/**
 * A heatmap of grid[iy][ix] over xs × ys, with optional scatter points and a best-point marker.
 * domain: [lo, hi] of the colour scale (shared between slices); unit: the colour scale's unit (e.g. "m").
 */
export function heatmap(svg, { grid, xs, ys, xLabel, yLabel, domain, rampName = "viridis", points = [], best = null, title = "", unit = "" }) {
  const { width: W, height: H } = viewBox(svg);
  const frame = { left: 46, top: 18, width: W - 104, height: H - 60 };
  const xDomain = [xs[0], xs[xs.length - 1]];
  const yDomain = [ys[0], ys[ys.length - 1]];
  const { g, sx, sy } = axes(frame, xDomain, yDomain, xLabel, yLabel, false);
  const cells = svgEl("g", { class: "cells" });
  const nx = xs.length;
  const ny = ys.length;
  const cw = frame.width / (nx - 1);
  const ch = frame.height / (ny - 1);
  const [lo, hi] = domain;
  for (let iy = 0; iy < ny; iy += 1) {
    for (let ix = 0; ix < nx; ix += 1) {
      const v = grid[iy][ix];
      const x = Math.max(frame.left, sx(xs[ix]) - cw / 2);
      const y = Math.max(frame.top, sy(ys[iy]) - ch / 2);
      const w = Math.min(frame.left + frame.width, sx(xs[ix]) + cw / 2) - x;
      const h = Math.min(frame.top + frame.height, sy(ys[iy]) + ch / 2) - y;
      cells.append(svgEl("rect", { x: x.toFixed(2), y: y.toFixed(2), width: (w + 0.4).toFixed(2), height: (h + 0.4).toFixed(2), fill: ramp(rampName, (v - lo) / (hi - lo || 1)) }));
    }
  }
  const marks = svgEl("g", { class: "marks" });
  for (const [x, y] of points) marks.append(svgEl("circle", { class: "obs", cx: sx(x), cy: sy(y), r: 2.4 }));
  if (best) {
    const [bx, by] = [sx(best[0]), sy(best[1])];
    const star = svgEl("path", { class: "best", d: `M${bx - 6},${by}H${bx + 6}M${bx},${by - 6}V${by + 6}` });
    star.append(svgEl("title", {}, `best morphology (${label(best[0])}, ${label(best[1])})`));
    marks.append(star);
  }
  const bar = svgEl("g", { class: "colorbar" });
  const bx = frame.left + frame.width + 10;
  const steps = 24;
  for (let k = 0; k < steps; k += 1) {
    const t = k / (steps - 1);
    const y = frame.top + frame.height - ((k + 1) / steps) * frame.height;
    bar.append(svgEl("rect", { x: bx, y: y.toFixed(2), width: 10, height: (frame.height / steps + 0.5).toFixed(2), fill: ramp(rampName, t) }));
  }
  bar.append(svgEl("text", { class: "tick", x: bx + 13, y: frame.top + 8 }, label(hi)));
  bar.append(svgEl("text", { class: "tick", x: bx + 13, y: frame.top + frame.height }, label(lo)));
  if (unit) bar.append(svgEl("text", { class: "tick unit", x: bx + 13, y: frame.top + frame.height / 2 + 3 }, unit));
  const heading = svgEl("text", { class: "chart-title", x: frame.left, y: 12 }, title);
  svg.replaceChildren(cells, g, marks, bar, heading);
  return nx * ny;
}
