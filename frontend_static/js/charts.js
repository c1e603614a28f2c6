// Small uPlot helpers: rolling live charts and static charts. uPlot is loaded from npm
// (/vendor/uplot) as the global `uPlot`.

export const COLORS = {
  left: "#0b63c4", // blue
  right: "#c2410c", // vermillion: distinguishable from blue for red-green colour blindness
  third: "#15803d",
  fourth: "#7c3aed",
  muted: "#6b7280",
};

const PALETTE = ["#0b63c4", "#c2410c", "#15803d", "#7c3aed", "#a16207", "#be185d", "#0e7490", "#4d7c0f"];

export function paletteColor(i) {
  return PALETTE[i % PALETTE.length];
}

// Live lines are 1 CSS px on a 1× display: Skia's hairline path, about half the raster cost of
// a 1.5–2 px anti-aliased stroke on a machine without a GPU (7 vs 13 ms of CPU for a redraw of
// the live page's 7 charts, measured in headless Chromium). References stay dashed.
const LIVE_LINE_PX = (window.devicePixelRatio || 1) > 1 ? 1.5 : 1;

function chartWidth(el) {
  return Math.max(240, Math.floor(el.getBoundingClientRect().width || 320));
}

// A chart of the last `windowS` seconds of some channels; push rows, draw on demand.
export class LiveChart {
  constructor(el, { title, unit, series, windowS = 8, height = 170, yRange = null }) {
    this.el = el;
    this.title = `${title} (${unit})`;
    // [{label, color, dash, index, scale, gate, gateMin}]: a sample whose `gate` channel is
    // below `gateMin` is a gap (no value), e.g. the CoP of an unloaded foot.
    this.series = series;
    this.windowS = windowS;
    this.x = [];
    this.ys = series.map(() => []);
    this.dirty = false;
    this.visible = true; // the page turns this off while the chart is scrolled out of view
    const opts = {
      title: this.title,
      width: chartWidth(el),
      height,
      // References are dashed: their legend marker too, or "left" and "left ref" look the same.
      legend: { live: false, markers: { dash: (u, i) => (u.series[i].dash ? "dashed" : "solid") } },
      cursor: { show: false },
      scales: { x: { time: false }, y: yRange ? { range: yRange } : { auto: true } },
      // A compact time axis (uPlot's default takes 80 of the 170 px): the plot keeps ~115 px,
      // room for 4–5 labelled y ticks instead of one.
      axes: [
        { label: "time (s)", stroke: "#374151", grid: { stroke: "#e5e7eb" }, size: 26, labelSize: 16, gap: 3, ticks: { size: 4 } },
        { stroke: "#374151", grid: { stroke: "#e5e7eb" }, size: 48, space: 22, gap: 3, ticks: { size: 4 } },
      ],
      series: [
        {},
        ...series.map((s) => ({
          label: s.label,
          stroke: s.color,
          width: LIVE_LINE_PX,
          dash: s.dash || undefined,
          points: { show: false },
        })),
      ],
    };
    this.plot = new uPlot(opts, [this.x, ...this.ys], el);
    el.setAttribute("role", "img");
    el.setAttribute("aria-label", `${title} (${unit}), live chart`);
  }

  push(t, row, cols, r) {
    this.x.push(t);
    for (let k = 0; k < this.series.length; k++) {
      const s = this.series[k];
      const gated = s.gate >= 0 && row[r * cols + s.gate] < s.gateMin;
      const v = s.index >= 0 && !gated ? row[r * cols + s.index] * (s.scale ?? 1) : null;
      this.ys[k].push(Number.isFinite(v) ? v : null);
    }
    this.dirty = true;
    if (!this.visible && this.x.length % 256 === 0) this.trim(); // not drawn: still bounded
  }

  trim() {
    const tEnd = this.x[this.x.length - 1];
    let cut = 0;
    while (cut < this.x.length && this.x[cut] < tEnd - this.windowS) cut++;
    if (cut > 0) {
      this.x.splice(0, cut);
      for (const y of this.ys) y.splice(0, cut);
    }
  }

  draw() {
    if (!this.dirty || !this.visible) return false;
    this.trim();
    this.plot.setData([this.x, ...this.ys]);
    this.dirty = false;
    return true;
  }

  resize() {
    this.plot.setSize({ width: chartWidth(this.el), height: this.plot.height });
  }

  destroy() {
    this.plot.destroy();
  }
}

// A static line/points chart: xs and several y series.
export function staticChart(el, { title, xLabel, unit, xs, series, height = 200, points = true }) {
  // Sessions and strides are counted: whole-number ticks only, a half step of margin.
  const lo = xs.length ? Math.min(...xs) - 0.5 : 0;
  const hi = xs.length ? Math.max(...xs) + 0.5 : 1;
  const opts = {
    title: `${title} (${unit})`,
    width: chartWidth(el),
    height,
    legend: { live: false },
    scales: { x: { time: false, range: [lo, hi] } },
    axes: [
      {
        label: xLabel,
        stroke: "#374151",
        grid: { stroke: "#e5e7eb" },
        values: (u, vals) => vals.map((v) => (Number.isInteger(v) ? String(v) : "")),
      },
      { stroke: "#374151", grid: { stroke: "#e5e7eb" }, size: 50 },
    ],
    series: [
      {},
      ...series.map((s, i) => ({
        label: s.label,
        stroke: s.color || paletteColor(i),
        width: 2,
        points: { show: points, size: 6 },
      })),
    ],
  };
  el.setAttribute("role", "img");
  el.setAttribute("aria-label", `${title}: chart`);
  return new uPlot(opts, [xs, ...series.map((s) => s.values)], el);
}
