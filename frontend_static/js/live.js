// The live session page: 3D view (viser, through the authenticated proxy), live charts from
// the telemetry WebSocket, e-stop (button + Esc), pause/resume, live sliders, fault banner.

import * as api from "./api.js";
import { COLORS, LiveChart, paletteColor } from "./charts.js";
import { h, humanise, toast } from "./dom.js";
import { TelemetryStream } from "./stream.js";

const TERMINAL = new Set(["completed", "stopped", "estopped", "interrupted"]);
const RAD2DEG = 180 / Math.PI;
// Charts redraw at ≤ 30 Hz (enough for the eye). When a redraw takes longer (a busy host: the
// page is descheduled mid-redraw), the page redraws less often, down to 10 Hz, so that it keeps
// spending ≤ 1/4 of its time redrawing; frames are then handled on arrival, not behind redraws.
const DRAW_PERIOD_MIN_MS = 33;
const DRAW_PERIOD_MAX_MS = 100;
const DRAW_BUSY_FRACTION = 0.25;
const CHART_EVERY = 2;
const VIEWER_REFRESH_MS = 4 * 60 * 1000; // the viewer cookie lives 10 min
const VIEWER_DEFER_MS = 3000; // the 3D view loads after the first live data, or after this
// A foot carrying less than this has no meaningful centre of pressure (the stream sends 0 m
// then): its CoP is left out of the chart instead of drawn as a jump to the foot's origin.
const COP_MIN_LOAD_N = 20;
const MM_PER_M = 1000;

// Numbers the benchmark and the browser tests read.
export const liveStats = {
  frames: 0,
  rows: 0,
  draws: 0,
  reconnects: 0,
  latencyMs: [], // tick → chart drawn (uPlot's canvas work done), per redraw
  arriveMs: [], // tick → frame in onmessage, per frame
  waitMs: [], // newest frame in onmessage → redraw starts, per redraw
  drawCostMs: [], // the redraw itself (all charts + sole map), per redraw
  drawPeriodMs: 0, // the current redraw pacing (adapts to the redraw's cost)
  lastWallS: 0,
  // the first sample's way to the screen (Unix s): stream header, the tick, its arrival, drawn
  first: { headerS: 0, tickS: 0, arriveS: 0, drawnS: 0 },
  sessionId: null,
  state: "idle",
};
window.exoLive = liveStats;
// The live charts' titles, series labels and kept samples (browser tests read them).
let liveCharts = [];
window.exoCharts = () => liveCharts.map((c) => ({ title: c.title, labels: c.series.map((s) => s.label), ys: c.ys }));

// Taxel positions on a 100×240 sole drawing, seen from above (left foot; the right one is
// mirrored), in the order of therapy.device.TAXEL_NAMES. Medial is toward the other foot.
const TAXELS = [
  ["heel", 50, 205],
  ["midfoot_medial", 68, 140],
  ["midfoot_lateral", 30, 140],
  ["met1", 70, 75],
  ["met5", 26, 85],
  ["hallux", 66, 25],
];
const SVG_NS = "http://www.w3.org/2000/svg";

function svg(tag, attrs) {
  const el = document.createElementNS(SVG_NS, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, String(v));
  return el;
}

// Blue → red, like the 3D view's sole heat map.
function pressureColor(v, full = 250) {
  const x = Math.max(0, Math.min(1, v / full));
  const stops = [[40, 60, 140], [30, 150, 200], [90, 200, 90], [250, 210, 40], [220, 40, 30]];
  const f = x * (stops.length - 1);
  const i = Math.min(stops.length - 2, Math.floor(f));
  const t = f - i;
  const c = stops[i].map((a, k) => Math.round(a + (stops[i + 1][k] - a) * t));
  return `rgb(${c[0]},${c[1]},${c[2]})`;
}

function soleMap() {
  const root = svg("svg", { viewBox: "0 0 250 250", width: 250, height: 250, role: "img", "aria-label": "Plantar pressure per taxel, both feet" });
  const cells = { left: [], right: [] };
  for (const [side, x0, mirror] of [["left", 15, false], ["right", 135, true]]) {
    const g = svg("g", { transform: mirror ? `translate(${x0 + 100},5) scale(-1,1)` : `translate(${x0},5)` });
    g.append(svg("path", { d: "M50 0 C85 0 95 40 90 90 C88 130 80 170 78 200 C76 235 24 235 22 200 C20 170 8 130 10 90 C5 40 15 0 50 0 Z", fill: "#f3f4f6", stroke: "#6b7280", "stroke-width": 2 }));
    for (const [, x, y] of TAXELS) {
      const c = svg("circle", { cx: x, cy: y, r: 14, fill: pressureColor(0), stroke: "#111827", "stroke-width": 1 });
      g.append(c);
      cells[side].push(c);
    }
    root.append(g);
    const label = svg("text", { x: x0 + 50, y: 248, "text-anchor": "middle", "font-size": 13, fill: "#111827" });
    label.textContent = side;
    root.append(label);
  }
  return { root, cells };
}

// Time (s, on the telemetry's t_s) a session spent paused before now, from its events:
// closed pause → resume stretches, and when the session is paused now, the open pause's start.
export function pausedBefore(events, status) {
  let closed = 0;
  let since = null;
  for (const e of events || []) {
    if (e.kind === "pause" && since === null && Number.isFinite(e.t_s)) since = e.t_s;
    else if (e.kind === "resume" && since !== null && Number.isFinite(e.t_s)) {
      closed += Math.max(0, e.t_s - since);
      since = null;
    }
  }
  return { closed, openSince: status === "paused" ? since : null };
}

// What made the device safe first: the therapist's e-stop, or a fault the device raised itself
// (the runner records both as events of kind "fault"; the e-stop's code is "estop").
export function stopCause(events) {
  const first = (events || []).find((e) => e.kind === "fault");
  if (!first) return null;
  const d = first.data || {};
  if (!d.code || d.code === "estop") return { kind: "estop" };
  return { kind: "fault", text: `${humanise(d.code)}${d.message ? ` (${d.message})` : ""}` };
}

export function stopBannerText(status, cause) {
  if (status === "estopped" && cause?.kind === "fault") {
    return `Fault: ${cause.text} — the device stopped itself: the actuators are off. The session is over.`;
  }
  if (status === "estopped") return "Emergency stop: the actuators are off. The session is over.";
  if (cause?.kind === "fault") return `Fault: ${cause.text} — the device made itself safe.`;
  return "";
}

// The device profile's joints by name ({kind, actuated}); {} when the list cannot be read
// (the charts then treat every joint as a revolute, actuated one).
async function deviceJoints(name) {
  try {
    const devices = await api.get("devices");
    const d = devices.find((x) => x.name === name);
    return Object.fromEntries((d?.joints || []).map((j) => [j.name, j]));
  } catch {
    return {};
  }
}

export async function renderLive(main, id, page) {
  let session = await api.get(`sessions/${id}`);
  const jointInfo = await deviceJoints(session.device);
  Object.assign(liveStats, { frames: 0, rows: 0, draws: 0, reconnects: 0, latencyMs: [], arriveMs: [], waitMs: [], drawCostMs: [], sessionId: id, state: "idle", first: { headerS: 0, tickS: 0, arriveS: 0, drawnS: 0 } });
  const snap = session.plan_snapshot || {};
  const mode = snap.mode || "";
  let currentMode = session.parameters?.mode || mode;
  // Gait speeds, parameter ranges, units and the modes they act in: GET /therapy/options.
  const opts = await api.therapyOptions();
  const SPEEDS = opts.gait_speeds;
  const guidance = opts.parameters.find((p) => p.name === "guidance_pct");
  const resistance = opts.parameters.find((p) => p.name === "resistance");
  const modeLabel = (m) => opts.modes.find((x) => x.name === m)?.label.split(" (")[0].toLowerCase() || m;
  const walks = Boolean(opts.trajectories.find((t) => t.name === snap.trajectory)?.uses_speed);
  const walkingNames = opts.trajectories.filter((t) => t.uses_speed).map((t) => t.label.split(" (")[0].toLowerCase());
  const walkingHint = `used by ${walkingNames.join(", ")} trajectories`;

  // ---- layout ----
  const statusBadge = h("span", { class: `badge badge-${session.status}`, id: "session-status", "aria-live": "polite" }, session.status);
  const connState = h("span", { class: "muted", id: "stream-state", "aria-live": "polite" }, "connecting…");
  const clock = h("span", { class: "mono", id: "session-clock" }, "t = 0.0 s");
  const banner = h("div", { class: "fault-banner", id: "fault-banner", role: "alert", hidden: true });
  const endNote = h("div", { class: "end-note", id: "end-note", hidden: true });

  const estop = h(
    "button",
    {
      class: "estop",
      id: "estop",
      type: "button",
      "aria-keyshortcuts": "Escape",
      title: "Emergency stop: actuators off at once (key: Esc)",
    },
    h("span", { class: "estop-label" }, "E-STOP"),
    h("span", { class: "estop-key" }, "press Esc"),
  );
  const pauseBtn = h("button", { class: "btn", id: "pause", type: "button" }, session.status === "paused" ? "Resume" : "Pause");
  const stopBtn = h("button", { class: "btn", id: "stop", type: "button" }, "End session");

  const soles = soleMap();
  const solesBox = h("figure", { class: "soles", id: "sole-map" }, soles.root, h("figcaption", { class: "muted small" }, "Plantar pressure (blue low → red high, 250 N full scale)"));
  const sliders = {};
  function slider(key, label, { min, max, step, value, format, hint }) {
    const id = `slider-${key}`;
    const input = h("input", { type: "range", id, name: key, min, max, step, value, "aria-describedby": `${id}-out ${id}-state` });
    const out = h("output", { id: `${id}-out`, for: id }, format(Number(value)));
    const state = h("span", { class: "slider-state", id: `${id}-state`, "aria-live": "polite" }, hint || "");
    input.setAttribute("aria-valuetext", format(Number(value)));
    sliders[key] = { input, out, state, format };
    return h("div", { class: "slider" }, h("label", { for: id }, label), h("div", { class: "slider-row" }, input, out), state);
  }
  const params = { ...(snap.parameters || {}), ...(session.parameters || {}) };
  const speedIdx = Math.max(0, SPEEDS.indexOf(params.speed ?? opts.default_gait_speed));
  // A change of guidance in some modes switches the loop's mode (passive → assist-as-needed).
  const guidanceSwitch = guidance.switches_mode || {};
  const guidanceHint = (m) =>
    guidanceSwitch[m]
      ? `${modeLabel(m)} = ${guidance.max} ${guidance.unit}; lowering it switches to ${modeLabel(guidanceSwitch[m])}`
      : `${guidance.max} ${guidance.unit} = position control`;
  const resistanceHint = `used in ${resistance.modes.map(modeLabel).join(", ")} mode`;
  const controls = h(
    "section",
    { class: "card controls", "aria-labelledby": "controls-title" },
    h("h2", { id: "controls-title" }, "Controls"),
    h("div", { class: "button-row" }, pauseBtn, stopBtn),
    solesBox,
    slider("guidance_pct", guidance.label, {
      min: guidance.min,
      max: guidance.max,
      step: 5,
      value: params.guidance_pct ?? guidance.default,
      format: (v) => `${v} ${guidance.unit}`,
      hint: guidanceHint(mode),
    }),
    slider("resistance", resistance.label, { min: resistance.min, max: resistance.max, step: 5, value: params.resistance ?? resistance.default, format: (v) => `${v} ${resistance.unit}`, hint: resistance.modes.includes(mode) ? "" : resistanceHint }),
    slider("speed", "Walking speed", { min: 0, max: SPEEDS.length - 1, step: 1, value: speedIdx, format: (v) => SPEEDS[v], hint: walks ? "" : walkingHint }),
    h(
      "p",
      { class: "kbd-help" },
      "Keyboard: ",
      h("kbd", {}, "Esc"),
      " emergency stop · ",
      h("kbd", {}, "Tab"),
      " to a slider, then ",
      h("kbd", {}, "←"),
      h("kbd", {}, "→"),
      " to adjust · ",
      h("kbd", {}, "P"),
      " pause / resume",
    ),
  );
  const iframe = h("iframe", { id: "viewer-frame", title: "3D view of the patient and exoskeleton", loading: "eager" });
  const viewerNote = h("p", { class: "muted small", id: "viewer-note" }, "Starting the 3D view…");
  // Hiding the view unloads it: on a machine without a GPU the 3D view costs the most CPU.
  const viewerToggle = h("button", { class: "btn btn-small", id: "viewer-toggle", type: "button", "aria-pressed": "false" }, "Hide 3D view");
  const viewer = h(
    "section",
    { class: "card viewer", "aria-labelledby": "viewer-title" },
    h("div", { class: "row-between" }, h("h2", { id: "viewer-title" }, "3D view"), viewerToggle),
    iframe,
    viewerNote,
  );
  let viewerUrl = null;
  let viewerHidden = sessionStorage.getItem("exoclinic.hide3d") === "1";
  function applyViewerVisibility() {
    viewerToggle.textContent = viewerHidden ? "Show 3D view" : "Hide 3D view";
    viewerToggle.setAttribute("aria-pressed", String(viewerHidden));
    iframe.hidden = viewerHidden;
    if (viewerHidden) iframe.removeAttribute("src");
    else if (viewerUrl && !iframe.getAttribute("src")) iframe.src = viewerUrl;
  }
  viewerToggle.addEventListener("click", () => {
    viewerHidden = !viewerHidden;
    sessionStorage.setItem("exoclinic.hide3d", viewerHidden ? "1" : "0");
    applyViewerVisibility();
  });
  const chartsEl = h("div", { class: "charts-grid live-charts", id: "live-charts" });
  // The live page keeps a right-hand gutter for the fixed E-STOP (styles.css): no control,
  // chart or legend is ever hidden under it.
  main.classList.add("live-page");
  page(
    `Session ${id} live`,
    estop, // first in the tab order; fixed in the corner so it is always in view
    h(
      "div",
      { class: "live-head" },
      h("h1", {}, `Session ${id}`),
      h("span", {}, `${session.device} · ${mode} · ${snap.trajectory || ""}`),
      statusBadge,
      clock,
      connState,
      h("a", { href: `#/patients/${session.patient_id}` }, "Patient"),
    ),
    banner,
    endNote,
    h("div", { class: "live-grid" }, viewer, controls),
    h("section", { class: "card", "aria-labelledby": "charts-title" }, h("h2", { id: "charts-title" }, "Live charts"), chartsEl),
  );

  // ---- state ----
  let ended = false;
  let charts = [];
  let tIndex = -1;
  let raf = 0;
  let lastDraw = 0;
  let stream = null;
  let pollTimer = null;
  let left = false; // the page was left: nothing more is started
  let viewerDefer = null;
  let viewerAllowed = false;
  function allowViewer() {
    if (viewerAllowed || left) return;
    viewerAllowed = true;
    clearTimeout(viewerDefer);
    openViewer();
    viewerTimer = setInterval(openViewer, VIEWER_REFRESH_MS);
  }
  let viewerTimer = null;

  // What stopped the device: a fault that ends in an e-stop is shown as that fault, not as if
  // someone had pressed E-STOP (and a fault after the therapist's e-stop is not the cause).
  // The session's events decide (`authoritative`); until they are read, the first cause seen.
  let cause = null;
  function noteCause(c, authoritative = false) {
    if (!c) return;
    // the event's "code (message)" refines the bare code the live status carried
    const richer = cause?.kind === "fault" && c.kind === "fault" && c.text.startsWith(cause.text);
    if (!cause || richer || authoritative) cause = c;
  }
  function setStatus(status, live) {
    // The stream and the API answer on different channels: a status computed before a newer
    // one (its device time t_s is older) can arrive after it, and is not shown.
    const tLive = Number.isFinite(live?.t_s) ? live.t_s : null;
    if (tLive !== null && tLive < statusT && !TERMINAL.has(status)) return;
    if (tLive !== null) statusT = tLive;
    notePause(status, tLive);
    statusBadge.textContent = status;
    statusBadge.className = `badge badge-${status}`;
    pauseBtn.textContent = status === "paused" ? "Resume" : "Pause";
    const fault = live?.fault == null ? "" : String(live.fault);
    const noFault = ["", "none", "ok", "0", "0.0"].includes(fault);
    if (!noFault) noteCause(fault === "estop" ? { kind: "estop" } : { kind: "fault", text: humanise(fault) });
    const text = stopBannerText(status, cause);
    if (text) showBanner(text);
    if (TERMINAL.has(status) && !ended) finish(status);
  }

  function showBanner(text) {
    banner.textContent = text;
    banner.hidden = false;
  }

  function finish(status) {
    ended = true;
    for (const b of [pauseBtn, stopBtn]) b.disabled = true;
    for (const s of Object.values(sliders)) s.input.disabled = true;
    endNote.hidden = false;
    endNote.replaceChildren(`Session ${status}. `, h("a", { href: `#/sessions/${id}/report`, id: "report-link" }, "Open the report"));
    stream?.close();
    liveStats.state = "ended";
    connState.textContent = "session over";
    if (status === "estopped" && !chartsEl.querySelector(".device-off-note")) {
      // the charts end where the device made itself safe: say so on them
      const at = Number.isFinite(statusT) && statusT > 0 ? ` at t = ${statusT.toFixed(1)} s` : "";
      chartsEl.classList.add("device-off");
      chartsEl.prepend(h("p", { class: "device-off-note", role: "status" }, `Device off${at}: the charts end where it stopped.`));
    }
    // An ended session has no live 3D view (its viser server is closed): say so instead of
    // "Starting the 3D view…"; the clock shows the recorded duration when the stream never ran.
    viewerNote.textContent = "The session is over: the live 3D view is closed (exo replay shows it again).";
    if (!viewerUrl) {
      // never opened (the page was loaded after the end): no empty frame, no toggle
      iframe.hidden = true;
      viewerToggle.hidden = true;
    }
    const recorded = session.summary?.duration_s;
    if (!clockText && Number.isFinite(recorded)) clock.textContent = `t = ${recorded.toFixed(1)} s`;
  }

  async function doEstop() {
    if (estop.dataset.sent === "1" && ended) return;
    estop.dataset.sent = "1";
    try {
      session = await api.post(`sessions/${id}/estop`);
      noteCause({ kind: "estop" });
      setStatus(session.status, session.live);
      toast("Emergency stop sent.", "error");
    } catch (err) {
      estop.dataset.sent = "";
      // A session that is already over cannot be stopped again: say so, do not hide it — but
      // do not make it read as a failed e-stop either (409: the device had stopped already).
      await refresh();
      if (err.status === 409 && TERMINAL.has(session.status)) {
        toast(`The session had already ended (${session.status}): the actuators are off.`, "error");
      } else toast(`E-stop: ${err.message}`, "error");
    }
  }

  async function togglePause() {
    if (ended) return;
    const action = statusBadge.textContent === "paused" ? "resume" : "pause";
    try {
      session = await api.post(`sessions/${id}/${action}`);
      setStatus(session.status, session.live);
    } catch (err) {
      toast(`${humanise(action)}: ${err.message}`, "error");
    }
  }

  async function stopSession() {
    try {
      session = await api.post(`sessions/${id}/stop`);
      setStatus(session.status, session.live);
    } catch (err) {
      toast(`End session: ${err.message}`, "error");
    }
  }

  estop.addEventListener("click", doEstop);
  pauseBtn.addEventListener("click", togglePause);
  stopBtn.addEventListener("click", stopSession);
  function onKey(ev) {
    if (ev.key === "Escape") {
      ev.preventDefault();
      doEstop();
    } else if ((ev.key === "p" || ev.key === "P") && !ev.ctrlKey && !ev.metaKey && !ev.altKey) {
      const tag = (ev.target && ev.target.tagName) || "";
      if (tag !== "INPUT" && tag !== "TEXTAREA") togglePause();
    }
  }
  document.addEventListener("keydown", onKey);
  // The 3D view is same-origin (proxied): Esc must e-stop while it has the focus, too.
  iframe.addEventListener("load", () => {
    try {
      iframe.contentWindow.addEventListener("keydown", onKey);
    } catch {
      /* not same-origin: the button stays the way to stop */
    }
  });

  // Sliders: send the new value when the therapist stops moving (debounced), show the result.
  for (const [key, s] of Object.entries(sliders)) {
    let timer = null;
    const send = async () => {
      const raw = Number(s.input.value);
      const value = key === "speed" ? SPEEDS[raw] : raw;
      const change = { [key]: value };
      // Lokomat practice: guidance below 100 % in a passive session is assist-as-needed.
      const switchTo = opts.parameters.find((p) => p.name === key)?.switches_mode?.[currentMode];
      if (switchTo) change.mode = switchTo;
      const parameters = change.mode ? { mode: change.mode, [key]: value } : change;
      s.state.textContent = "sending…";
      try {
        const res = await api.patch(`sessions/${id}/parameters`, { parameters });
        const applied = res.parameters?.[key];
        if (change.mode) currentMode = change.mode;
        const modeNote = change.mode ? ` (mode now ${change.mode})` : "";
        s.state.textContent = (applied === value ? "applied" : `sent (now ${applied ?? value})`) + modeNote;
        s.input.dataset.applied = String(value);
        updateSliderAvailability();
      } catch (err) {
        s.state.textContent = `not applied: ${err.message}`;
      }
    };
    s.input.addEventListener("input", () => {
      const v = Number(s.input.value);
      s.out.textContent = s.format(v);
      s.input.setAttribute("aria-valuetext", s.format(v));
      clearTimeout(timer);
      timer = setTimeout(send, 250);
    });
  }

  function updateSliderAvailability() {
    const resist = sliders.resistance;
    const resists = resistance.modes.includes(currentMode);
    resist.input.disabled = ended || !resists;
    if (!resists) resist.state.textContent = resistanceHint;
    const speed = sliders.speed;
    speed.input.disabled = ended || !walks;
    if (!walks) speed.state.textContent = walkingHint;
  }
  updateSliderAvailability();

  // ---- charts from the stream header ----
  let builtFor = "";
  function buildCharts(channels) {
    // A reconnect announces the same channels: keep the charts and their history.
    const key = channels.join("|");
    if (key === builtFor && charts.length) return;
    builtFor = key;
    for (const c of charts) c.destroy();
    visibility.disconnect();
    charts = [];
    chartsEl.replaceChildren();
    const idx = new Map(channels.map((c, i) => [c, i]));
    tIndex = idx.get("t_s") ?? -1;
    taxelIdx = Object.fromEntries(
      ["left", "right"].map((side) => [side, TAXELS.map(([n]) => idx.get(`plantar_n.${side}.${n}`) ?? -1)]),
    );
    const joints = [];
    for (const c of channels) {
      const m = /^q_rad\.(left|right)_(.+)$/.exec(c);
      if (m && !joints.includes(m[2])) joints.push(m[2]);
    }
    const add = (opts) => {
      const box = h("div", { class: "chart" });
      chartsEl.append(box);
      const chart = new LiveChart(box, opts);
      charts.push(chart);
      liveCharts = charts;
      visibility.observe(box);
      return chart;
    };
    for (const j of joints) {
      // A prismatic joint's q is in metres (the channel keeps the q_rad name): charted in mm.
      const prismatic = jointInfo[j]?.kind === "prismatic";
      const scale = prismatic ? MM_PER_M : RAD2DEG;
      const series = [];
      for (const side of ["left", "right"]) {
        const color = COLORS[side];
        const q = idx.get(`q_rad.${side}_${j}`);
        const r = idx.get(`q_ref_rad.${side}_${j}`);
        if (q !== undefined) series.push({ label: `${side}`, color, index: q, scale });
        if (r !== undefined) series.push({ label: `${side} ref`, color, dash: [6, 4], index: r, scale });
      }
      add({ title: `${humanise(j)}: ${prismatic ? "position" : "angle"} vs reference`, unit: prismatic ? "mm" : "°", series });
    }
    // Device torque of the driven joints only: a passive joint (no drive) has none to show.
    const driven = (c) => jointInfo[c.split(".")[1].replace(/^(left|right)_/, "")]?.actuated !== false;
    const tau = channels.filter((c) => c.startsWith("tau_device_nm.") && driven(c));
    for (const side of ["left", "right"]) {
      const mine = tau.filter((c) => c.startsWith(`tau_device_nm.${side}_`));
      if (!mine.length) continue;
      add({
        title: `Device torque, ${side} leg`,
        unit: "N·m",
        series: mine.map((c, i) => ({ label: humanise(c.split(".")[1].replace(`${side}_`, "")), color: paletteColor(i), index: idx.get(c) })),
      });
    }
    add({
      title: "Plantar force per foot",
      unit: "N",
      series: ["left", "right"].map((side) => ({ label: side, color: COLORS[side], index: idx.get(`grf_n.${side}`) ?? -1 })),
    });
    add({
      title: "Centre of pressure",
      unit: "cm",
      series: ["left", "right"].flatMap((side) => [
        { label: `${side} AP`, color: COLORS[side], index: idx.get(`cop_m.${side}.x`) ?? -1, scale: 100, gate: idx.get(`grf_n.${side}`) ?? -1, gateMin: COP_MIN_LOAD_N },
        { label: `${side} ML`, color: COLORS[side], dash: [3, 3], index: idx.get(`cop_m.${side}.y`) ?? -1, scale: 100, gate: idx.get(`grf_n.${side}`) ?? -1, gateMin: COP_MIN_LOAD_N },
      ]),
    });
  }

  let pendingWall = 0;
  let pendingArrive = 0;
  let rowCount = 0;
  let taxelIdx = null;
  let lastRow = null;
  let drawTimer = 0;
  let drawPeriod = DRAW_PERIOD_MIN_MS;
  let drawCostAvg = 0;
  let clockText = "";
  // The session clock is therapy time: it stops while the session is paused (the loop keeps
  // ticking, holding the limb, so the telemetry's t_s runs on). Paused stretches are measured
  // on t_s: those before the page opened from the session's pause/resume events, later ones
  // from the status changes the stream sends.
  let statusT = -Infinity; // device time of the newest status shown
  const before = pausedBefore(session.events, session.status);
  let pausedAt = before.openSince; // t_s when the current pause began (null: not paused)
  let pausedTotal = before.closed;
  function latestT() {
    return lastRow && tIndex >= 0 ? lastRow[tIndex] : null;
  }
  function notePause(status, tLive) {
    const t = tLive ?? latestT();
    if (status === "paused" && pausedAt === null) pausedAt = t;
    else if (status !== "paused" && pausedAt !== null) {
      if (t !== null) pausedTotal += Math.max(0, t - pausedAt);
      pausedAt = null;
    }
  }
  const soleFill = { left: [], right: [] };
  function onFrame({ rows, cols, wall, values }) {
    liveStats.frames += 1;
    liveStats.rows += rows;
    for (let r = 0; r < rows; r++) {
      const t = tIndex >= 0 ? values[r * cols + tIndex] : wall[r];
      // Charts plot every CHART_EVERY-th sample (50 Hz: a gait cycle is ~1 s); the newest one
      // is always plotted, so the latency is that of the stream.
      if (++rowCount % CHART_EVERY === 0 || r === rows - 1) {
        for (const c of charts) c.push(t, values, cols, r);
      }
    }
    if (rows && !liveStats.first.tickS) {
      liveStats.first.tickS = wall[0];
      liveStats.first.arriveS = Date.now() / 1000;
    }
    if (rows) {
      lastRow = values.subarray((rows - 1) * cols, rows * cols);
      pendingWall = wall[rows - 1];
      pendingArrive = performance.now();
      keep(liveStats.arriveMs, Date.now() - pendingWall * 1000);
    }
    scheduleDraw();
  }

  // One redraw per animation frame at most, and at most one every drawPeriod ms: a frame that
  // arrives sooner waits on a timer (not on a spinning requestAnimationFrame loop, whose empty
  // frames still cost a compositor commit each). All DOM writes happen in draw().
  function scheduleDraw() {
    if (raf || drawTimer) return;
    const wait = lastDraw + drawPeriod - performance.now();
    if (wait <= 1) {
      raf = requestAnimationFrame(draw);
    } else {
      drawTimer = setTimeout(() => {
        drawTimer = 0;
        raf = requestAnimationFrame(draw);
      }, wait);
    }
  }

  function draw() {
    raf = 0;
    const start = performance.now();
    lastDraw = start;
    const wallDrawn = pendingWall;
    const arrived = pendingArrive;
    let drew = false;
    for (const c of charts) drew = c.draw() || drew;
    if (lastRow && tIndex >= 0) {
      const t = lastRow[tIndex];
      if (pausedAt === null && statusBadge.textContent === "paused") pausedAt = t; // paused before the first row
      const shown = Math.max(0, (pausedAt ?? t) - pausedTotal);
      const text = `t = ${shown.toFixed(1)} s${pausedAt !== null ? " · paused" : ""}`;
      if (text !== clockText) clock.textContent = clockText = text;
    }
    if (lastRow && taxelIdx) {
      for (const side of ["left", "right"]) {
        taxelIdx[side].forEach((i, k) => {
          if (i < 0) return;
          const fill = pressureColor(lastRow[i]);
          if (fill !== soleFill[side][k]) soles.cells[side][k].setAttribute("fill", (soleFill[side][k] = fill));
        });
      }
    }
    if (drew && wallDrawn) {
      // uPlot draws in a microtask queued by setData: this one runs after it.
      queueMicrotask(() => {
        // End-to-end latency: the tick's wall-clock time → its sample drawn on the canvas.
        keep(liveStats.latencyMs, Date.now() - wallDrawn * 1000);
        keep(liveStats.waitMs, start - arrived);
        const cost = performance.now() - start;
        keep(liveStats.drawCostMs, cost);
        drawCostAvg += 0.2 * (cost - drawCostAvg);
        drawPeriod = Math.min(DRAW_PERIOD_MAX_MS, Math.max(DRAW_PERIOD_MIN_MS, drawCostAvg / DRAW_BUSY_FRACTION));
        liveStats.drawPeriodMs = drawPeriod;
        liveStats.lastWallS = wallDrawn;
        if (!liveStats.draws) {
          liveStats.first.drawnS = Date.now() / 1000;
          setTimeout(allowViewer, 0); // the first data is on screen: now the 3D view
        }
        liveStats.draws += 1;
      });
    }
  }

  // Charts scrolled out of view keep their data but are not redrawn until they come back.
  const visibility = new IntersectionObserver((entries) => {
    for (const e of entries) {
      const chart = charts.find((c) => c.el === e.target);
      if (chart) chart.visible = e.isIntersecting;
    }
    scheduleDraw();
  });

  function keep(list, v) {
    list.push(v);
    if (list.length > 20000) list.splice(0, 10000);
  }

  function onResize() {
    for (const c of charts) c.resize();
  }
  window.addEventListener("resize", onResize);

  // ---- stream ----
  function startStream() {
    stream = new TelemetryStream(id, {
      onHeader: (msg) => {
        if (!liveStats.first.headerS) liveStats.first.headerS = Date.now() / 1000;
        buildCharts(msg.channels);
      },
      onFrame,
      onStatus: (msg) => {
        if (msg.status) setStatus(msg.status, msg);
      },
      onEnd: () => refresh(),
      onState: (state, ev) => {
        liveStats.state = state;
        liveStats.reconnects = stream.stats.reconnects;
        const text = {
          connecting: "connecting…",
          live: "live",
          reconnecting: "connection lost, reconnecting…",
          ended: "stream ended",
          refused: `stream refused (${ev?.reason || ev?.code})`,
        }[state];
        connState.textContent = text || state;
        // (a scheduled session's stream is held open by the server until it runs: a refusal
        // means the session is over, or the login or role does not allow it)
        if (state === "refused") refresh();
      },
    });
    window.exoStream = stream;
    stream.connect();
  }

  async function refresh() {
    try {
      session = await api.get(`sessions/${id}`);
      noteCause(stopCause(session.events), true);
      setStatus(session.status, session.live);
    } catch {
      /* keep the last state; the next poll retries */
    }
  }

  async function openViewer() {
    try {
      const v = await api.post(`sessions/${id}/viewer`);
      viewerUrl = v.url;
      applyViewerVisibility();
      viewerNote.textContent = "Drag to orbit, scroll to zoom; camera presets in the panel.";
    } catch (err) {
      viewerNote.textContent = `3D view unavailable: ${err.message}`;
    }
  }

  applyViewerVisibility();
  if (TERMINAL.has(session.status)) {
    noteCause(stopCause(session.events), true);
    setStatus(session.status, session.live);
  } else {
    startStream();
    // The 3D view waits for the first live data (or VIEWER_DEFER_MS): loading viser's client
    // holds the page's main thread, and on a busy PC it held up the first chart by seconds.
    viewerDefer = setTimeout(allowViewer, VIEWER_DEFER_MS);
  }
  let polls = 0;
  pollTimer = setInterval(() => {
    // A live stream carries every status change: then polling is only the fallback (every 5 s),
    // which keeps 5 open pages from costing the server (and the loop's host) 5 requests a second.
    if (!ended && (liveStats.state !== "live" || ++polls % 5 === 0)) refresh();
  }, 1000);

  return () => {
    main.classList.remove("live-page");
    left = true;
    stream?.close();
    clearTimeout(viewerDefer);
    clearInterval(pollTimer);
    clearInterval(viewerTimer);
    cancelAnimationFrame(raf);
    clearTimeout(drawTimer);
    visibility.disconnect();
    document.removeEventListener("keydown", onKey);
    window.removeEventListener("resize", onResize);
    for (const c of charts) c.destroy();
  };
}
