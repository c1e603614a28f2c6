// ExoClinic dashboard: hash router and the pages (login, patients, patient, report).
// The live session page is in live.js.

import * as api from "./api.js";
import { staticChart, paletteColor } from "./charts.js";
import { clear, deg, field, fmt, h, humanise, setFieldError, showServerErrors, toast } from "./dom.js";
import { renderLive, stopCause } from "./live.js";

const main = document.getElementById("main");
let cleanup = null; // the current page's teardown (live page: stream, timers)
let me = null;

// Modes, trajectories, gait speeds, scenarios, gait joints and parameter ranges come from the
// API (GET /therapy/options: therapy's own lists); nothing here repeats them.
const choices = (list, selected) => list.map((c) => ({ value: c.name, label: c.label, selected: c.name === selected }));
const paramOf = (opts, name) => opts.parameters.find((p) => p.name === name);
// A regular expression matching any of the gait joints' names.
const jointsPattern = (joints) => joints.map((j) => j.replace(/[^a-z0-9_]/gi, "")).join("|");

function page(title, ...children) {
  document.title = `${title} · ExoClinic`;
  clear(main);
  main.append(...children);
  main.focus({ preventScroll: true });
}

function errorBox(err) {
  return h("p", { class: "error-box", role: "alert" }, err.message || String(err));
}

// -- login --------------------------------------------------------------------------------
function renderLogin() {
  const user = field("Username", { name: "username", autocomplete: "username", required: true });
  const pass = field("Password", {
    name: "password",
    type: "password",
    autocomplete: "current-password",
    required: true,
  });
  const status = h("p", { class: "form-status", role: "alert" });
  const form = h(
    "form",
    { class: "card narrow", "aria-labelledby": "login-title", novalidate: true },
    h("h1", { id: "login-title" }, "Log in"),
    user.wrap,
    pass.wrap,
    h("button", { class: "btn btn-primary", type: "submit" }, "Log in"),
    status,
  );
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    setFieldError(user, user.control.value.trim() ? "" : "Enter your username.");
    setFieldError(pass, pass.control.value ? "" : "Enter your password.");
    if (!user.control.value.trim() || !pass.control.value) return;
    status.textContent = "";
    try {
      await api.login(user.control.value.trim(), pass.control.value);
      await loadMe();
      location.hash = "#/patients";
    } catch (err) {
      status.textContent = err.status === 401 ? "Wrong username or password." : err.message;
    }
  });
  page("Log in", form);
  user.control.focus();
}

async function loadMe() {
  try {
    me = await api.get("users/me");
  } catch {
    me = null;
  }
  document.getElementById("whoami").textContent = me ? `${me.full_name || me.username} (${me.role})` : "";
  document.getElementById("logout").hidden = !me;
}

// -- patients -----------------------------------------------------------------------------
function patientName(p) {
  return p.last_name ? `${p.last_name}, ${p.first_name}` : `Patient ${p.id}`;
}

async function renderPatients() {
  const search = h("input", {
    id: "patient-search",
    type: "search",
    placeholder: "Name, MRN or diagnosis",
    autocomplete: "off",
    maxlength: 100,
  });
  const tbody = h("tbody");
  const count = h("p", { class: "muted", "aria-live": "polite" });
  const table = h(
    "table",
    { class: "table", "aria-describedby": "patients-count" },
    h("caption", { class: "sr-only" }, "Patients"),
    h(
      "thead",
      {},
      h("tr", {}, ["Name", "MRN", "Born", "Affected side", "Diagnosis"].map((t) => h("th", { scope: "col" }, t))),
    ),
    tbody,
  );
  count.id = "patients-count";
  let seq = 0;
  async function load() {
    const mine = ++seq;
    try {
      const res = await api.get("patients", { q: search.value.trim(), limit: 100 });
      if (mine !== seq) return;
      clear(tbody);
      for (const p of res.items) {
        tbody.append(
          h(
            "tr",
            {},
            h("td", {}, h("a", { href: `#/patients/${p.id}` }, patientName(p))),
            h("td", {}, p.mrn ?? "–"),
            h("td", {}, p.birth_date ?? (p.age_years !== undefined ? `${p.age_years} y` : "–")),
            h("td", {}, p.affected_side),
            h("td", {}, p.diagnosis || "–"),
          ),
        );
      }
      count.textContent = `${res.total} patient${res.total === 1 ? "" : "s"}`;
    } catch (err) {
      count.textContent = err.message;
    }
  }
  let timer = null;
  search.addEventListener("input", () => {
    clearTimeout(timer);
    timer = setTimeout(load, 200);
  });
  page(
    "Patients",
    h(
      "section",
      { class: "card" },
      h("div", { class: "row-between" }, h("h1", {}, "Patients")),
      h("div", { class: "field" }, h("label", { for: "patient-search" }, "Search patients"), search),
      count,
      table,
    ),
    newPatientForm(load),
  );
  await load();
}

function newPatientForm(onCreated) {
  const f = {
    mrn: field("MRN", { name: "mrn", required: true, maxlength: 64 }, { hint: "Letters, digits, - and _" }),
    first_name: field("First name", { name: "first_name", required: true, maxlength: 100 }),
    last_name: field("Last name", { name: "last_name", required: true, maxlength: 100 }),
    birth_date: field("Birth date", { name: "birth_date", type: "date", required: true }),
    sex: field("Sex", { name: "sex" }, { options: ["female", "male", "other", "unknown"] }),
    height_m: field("Height (m)", { name: "height_m", type: "number", step: "0.01", min: "0.51", max: "2.5", required: true }),
    mass_kg: field("Mass (kg)", { name: "mass_kg", type: "number", step: "0.1", min: "10.1", max: "300", required: true }),
    affected_side: field("Affected side", { name: "affected_side" }, { options: ["left", "right", "none"] }),
    diagnosis: field("Diagnosis", { name: "diagnosis", maxlength: 500 }),
  };
  const status = h("p", { class: "form-status", role: "alert" });
  const form = h(
    "form",
    { id: "new-patient", novalidate: true, "aria-labelledby": "new-patient-title" },
    h("div", { class: "grid3" }, Object.values(f).map((x) => x.wrap)),
    h("button", { class: "btn btn-primary", type: "submit" }, "Create patient"),
    status,
  );
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const v = Object.fromEntries(Object.entries(f).map(([k, x]) => [k, x.control.value.trim()]));
    const errors = {};
    if (!/^[A-Za-z0-9_-]{1,64}$/.test(v.mrn)) errors.mrn = "MRN: 1–64 letters, digits, - or _.";
    if (!v.first_name) errors.first_name = "Enter the first name.";
    if (!v.last_name) errors.last_name = "Enter the last name.";
    if (!v.birth_date || new Date(v.birth_date) > new Date()) errors.birth_date = "Enter a birth date in the past.";
    // The server's bounds are exclusive at 0.5 m and 10 kg (backend/schemas/patients.py).
    const hm = Number(v.height_m);
    if (!(hm > 0.5 && hm <= 2.5)) errors.height_m = "Height must be more than 0.5 m and at most 2.5 m.";
    const mk = Number(v.mass_kg);
    if (!(mk > 10 && mk <= 300)) errors.mass_kg = "Mass must be more than 10 kg and at most 300 kg.";
    for (const [k, x] of Object.entries(f)) setFieldError(x, errors[k]);
    if (Object.keys(errors).length) {
      status.textContent = "Please correct the marked fields.";
      f[Object.keys(errors)[0]].control.focus();
      return;
    }
    status.textContent = "";
    try {
      const p = await api.post("patients", { ...v, height_m: hm, mass_kg: mk });
      toast(`Patient ${patientName(p)} created.`);
      form.reset();
      onCreated?.();
      location.hash = `#/patients/${p.id}`;
    } catch (err) {
      const rest = showServerErrors(f, err);
      status.textContent = rest.length ? rest.join("; ") : "Please correct the marked fields.";
    }
  });
  return h(
    "details",
    { class: "card" },
    h("summary", {}, h("h2", { id: "new-patient-title", class: "inline" }, "New patient")),
    form,
  );
}

// -- one patient --------------------------------------------------------------------------
async function renderPatient(id) {
  let p;
  try {
    p = await api.get(`patients/${id}`);
  } catch (err) {
    page("Patient", errorBox(err));
    return;
  }
  const details = h(
    "dl",
    { class: "details" },
    [
      ["MRN", p.mrn ?? "–"],
      ["Born", p.birth_date ?? (p.age_years !== undefined ? `${p.age_years} y` : "–")],
      ["Sex", p.sex],
      ["Height", `${fmt(p.height_m, 2)} m`],
      ["Mass", `${fmt(p.mass_kg, 1)} kg`],
      ["Affected side", p.affected_side],
      ["Diagnosis", p.diagnosis || "–"],
    ].map(([k, v]) => [h("dt", {}, k), h("dd", {}, v)]),
  );
  const romRows = Object.entries(p.rom_limits_rad || {}).map(([j, [lo, hi]]) =>
    h("tr", {}, h("th", { scope: "row" }, humanise(j)), h("td", {}, fmt(deg(lo), 0)), h("td", {}, fmt(deg(hi), 0))),
  );
  const rom = h(
    "section",
    { class: "card", "aria-labelledby": "rom-title" },
    h("h2", { id: "rom-title" }, "Range of motion limits"),
    romRows.length
      ? h(
          "table",
          { class: "table compact" },
          h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Joint"), h("th", { scope: "col" }, "Min (°)"), h("th", { scope: "col" }, "Max (°)"))),
          h("tbody", {}, romRows),
        )
      : h("p", { class: "muted" }, "Device defaults (no patient-specific limits recorded)."),
  );
  const history = h("tbody");
  const historySection = h(
    "section",
    { class: "card", "aria-labelledby": "history-title" },
    h("h2", { id: "history-title" }, "Session history"),
    h(
      "table",
      { class: "table" },
      h("thead", {}, h("tr", {}, ["Session", "Created", "Device", "Mode", "Status", ""].map((t) => h("th", { scope: "col" }, t)))),
      history,
    ),
  );
  const progress = h("div", { class: "charts-grid", id: "progress-charts" });
  page(
    patientName(p),
    h("div", { class: "row-between" }, h("h1", {}, patientName(p)), h("a", { class: "btn", href: "#/patients" }, "All patients")),
    h("div", { class: "grid2" }, h("section", { class: "card", "aria-labelledby": "details-title" }, h("h2", { id: "details-title" }, "Details"), details), rom),
    await newSessionForm(p),
    historySection,
    h("section", { class: "card", "aria-labelledby": "progress-title" }, h("h2", { id: "progress-title" }, "Progress across sessions"), progress),
  );
  try {
    const sessions = await api.get("sessions", { patient_id: id, limit: 100 });
    for (const s of sessions.items) {
      const live = s.status === "running" || s.status === "paused";
      history.append(
        h(
          "tr",
          {},
          h("td", {}, `#${s.id}`),
          h("td", {}, new Date(s.created_at).toLocaleString()),
          h("td", {}, s.device),
          h("td", {}, s.plan_snapshot?.mode ?? "–"),
          h("td", {}, h("span", { class: `badge badge-${s.status}` }, s.status)),
          h(
            "td",
            {},
            live
              ? h("a", { href: `#/sessions/${s.id}/live` }, "Open live view")
              : ["completed", "stopped", "estopped", "interrupted"].includes(s.status)
                ? h("a", { href: `#/sessions/${s.id}/report` }, "Report")
                : "",
          ),
        ),
      );
    }
    if (!sessions.items.length) history.append(h("tr", {}, h("td", { colspan: 6, class: "muted" }, "No sessions yet.")));
  } catch (err) {
    history.append(h("tr", {}, h("td", { colspan: 6 }, err.message)));
  }
  try {
    const [prog, opts] = await Promise.all([api.get(`patients/${id}/progress`), api.therapyOptions()]);
    renderProgress(progress, prog, opts.gait_joints);
  } catch (err) {
    progress.append(errorBox(err));
  }
}

// Pick the progress metrics by name (the report's dotted keys) and chart them per session.
export function progressSeries(prog, gaitJoints) {
  const sessions = prog.sessions || [];
  const keys = new Set(sessions.flatMap((s) => Object.keys(s.metrics || {})));
  const pick = (re) => [...keys].filter((k) => re.test(k)).sort();
  const val = (k, scale = 1) => sessions.map((s) => (k in (s.metrics || {}) ? s.metrics[k] * scale : null));
  const charts = [];
  const gait = new RegExp(`^joints\\.[a-z_]*(${jointsPattern(gaitJoints)})\\.rom_deg$`);
  const rom = pick(/^joints\.[a-z_]+\.rom_deg$/).filter((k) => gait.test(k));
  charts.push({ title: "Range of motion achieved", unit: "°", series: rom.map((k) => ({ label: humanise(k.split(".")[1]), values: val(k) })) });
  const assist = pick(/assistance_fraction$/).slice(0, 1);
  const guid = pick(/^guidance_pct\.mean$/);
  charts.push({
    title: "Assistance",
    unit: "%",
    series: [
      ...assist.map((k) => ({ label: "Device share of work", values: val(k, 100) })),
      ...guid.map(() => ({ label: "Mean guidance", values: val(guid[0]) })),
    ],
  });
  const cad = pick(/cadence/).slice(0, 1);
  charts.push({ title: "Cadence", unit: "steps/min", series: cad.map((k) => ({ label: "Cadence", values: val(k) })) });
  const sym = pick(/symmetry/).slice(0, 2);
  charts.push({ title: "Symmetry", unit: "index (0 = symmetric)", series: sym.map((k) => ({ label: humanise(k.split(".").pop()), values: val(k) })) });
  return { xs: sessions.map((_, i) => i + 1), charts };
}

function renderProgress(el, prog, gaitJoints) {
  const { xs, charts } = progressSeries(prog, gaitJoints);
  if (!xs.length) {
    el.append(h("p", { class: "muted" }, "No finished sessions yet: progress appears after the first one."));
    return;
  }
  for (const c of charts) {
    const box = h("div", { class: "chart" });
    el.append(box);
    if (!c.series.length) {
      box.append(h("p", { class: "muted" }, `${c.title}: no data in the reports yet.`));
      continue;
    }
    staticChart(box, { title: c.title, xLabel: "session", unit: c.unit, xs, series: c.series.map((s, i) => ({ ...s, color: paletteColor(i) })) });
  }
}

async function newSessionForm(patient) {
  let devices = [];
  try {
    devices = await api.get("devices");
  } catch {
    devices = [];
  }
  const opts = await api.therapyOptions();
  const guidance = paramOf(opts, "guidance_pct");
  const resistance = paramOf(opts, "resistance");
  const number = (p) => ({ type: "number", min: String(p.min), max: String(p.max), step: "1", value: String(p.default) });
  const inModes = (p) => p.modes.map((m) => opts.modes.find((x) => x.name === m)?.label.split(" (")[0] || m).join(", ");
  const f = {
    device: field("Device", { name: "device", required: true }, { options: devices.map((d) => ({ value: d.name, label: `${d.title || d.name}` })) }),
    scenario: field("Setting", { name: "scenario" }, { options: choices(opts.scenarios, opts.default_scenario) }),
    trajectory: field("Trajectory", { name: "trajectory" }, { options: choices(opts.trajectories) }),
    mode: field("Mode", { name: "mode" }, { options: choices(opts.modes) }),
    speed: field("Walking speed", { name: "speed" }, { options: opts.gait_speeds.map((s) => ({ value: s, label: s, selected: s === opts.default_gait_speed })) }),
    guidance_pct: field(`${guidance.label} (${guidance.unit})`, { name: "guidance_pct", ...number(guidance) }, { hint: `${inModes(guidance)} mode: ${guidance.min} = transparent, ${guidance.max} = position control` }),
    resistance: field(`${resistance.label} (${resistance.unit})`, { name: "resistance", ...number(resistance) }, { hint: `${inModes(resistance)} mode: ${resistance.min}–${resistance.max}` }),
    duration_s: field("Duration (s)", { name: "duration_s", type: "number", min: "5", max: "7200", step: "1", value: "120", required: true }),
  };
  // What the chosen device offers this patient (GET /patients/{id}/session-choices: each
  // setting, trajectory, mode and walking speed checked as a start is), and what it withholds
  // and why: the selects offer only what runs; the reasons are shown in plain words.
  const withheldBox = h("details", { class: "withheld", hidden: true }, h("summary", {}, "Not offered"), h("ul", {}));
  const catalogue = new Map();
  let offer = null; // the chosen device's, once it came
  let speedWanted = null; // a new device starts at its default walking speed
  const labelOf = (list, name) => list.find((x) => x.name === name)?.label.split(" (")[0] || name;
  const fill = (f_, values, labels, keep) => {
    const was = keep ?? f_.control.value;
    clear(f_.control);
    for (const v of values) f_.control.append(h("option", { value: v, selected: v === was }, labels(v)));
    if (!values.includes(was) && values.length) f_.control.value = values[0];
    f_.control.disabled = values.length === 0;
  };
  const uniq = (xs) => [...new Set(xs)];
  const matching = (keys) => (offer?.offered || []).filter((c) => Object.entries(keys).every(([k, v]) => c[k] === v));
  const refresh = (keepScenario) => {
    if (!offer) return; // still loading: the selects stay as they are
    const scenarios = uniq(offer.offered.map((c) => c.scenario));
    const order = opts.scenarios.map((x) => x.name);
    scenarios.sort((a, b) => order.indexOf(a) - order.indexOf(b));
    fill(f.scenario, scenarios, (n) => opts.scenarios.find((x) => x.name === n)?.label || n, keepScenario);
    const scenario = f.scenario.control.value;
    const trajectories = uniq(matching({ scenario }).map((c) => c.trajectory));
    fill(f.trajectory, trajectories, (n) => opts.trajectories.find((x) => x.name === n)?.label || n);
    const trajectory = f.trajectory.control.value;
    const modes = opts.modes.map((m) => m.name).filter((m) => matching({ scenario, trajectory, mode: m }).length);
    fill(f.mode, modes, (n) => opts.modes.find((x) => x.name === n)?.label || n);
    const mode = f.mode.control.value;
    const speeds = opts.gait_speeds.filter((sp) => matching({ scenario, trajectory, mode, speed: sp }).length);
    const walks = opts.trajectories.find((t) => t.name === trajectory)?.uses_speed;
    fill(f.speed, walks ? speeds : [], (sp) => offer.speed_labels[sp] || sp, speedWanted || f.speed.control.value);
    speedWanted = null;
    f.speed.wrap.hidden = !walks;
    // why the speeds or modes missing here are not offered (plain words, then the detail)
    const here = offer.withheld.filter((w) => w.scenario === scenario && w.trajectory === trajectory && (w.mode === mode || !modes.includes(w.mode)));
    const list = withheldBox.querySelector("ul");
    clear(list);
    const byReason = new Map();
    for (const w of here) {
      const what = [labelOf(opts.modes, w.mode), w.speed ? offer.speed_labels[w.speed] || w.speed : null].filter(Boolean).join(" · ");
      byReason.set(w.reason, [...(byReason.get(w.reason) || []), what]);
    }
    for (const [reason, whats] of byReason) list.append(h("li", {}, h("strong", {}, uniq(whats).join(", ")), ": ", reason));
    withheldBox.hidden = byReason.size === 0;
    withheldBox.querySelector("summary").textContent = `Not offered here (${here.length}): why`;
  };
  const deviceDefaults = (name) => devices.find((d) => d.name === name) || {};
  const loadChoices = async () => {
    const name = f.device.control.value;
    if (!name) return;
    offer = null;
    startBtn.disabled = true;
    status.textContent = "Checking what this device offers the patient…";
    if (!catalogue.has(name)) catalogue.set(name, api.get(`patients/${patient.id}/session-choices`, { device: name }));
    let got;
    try {
      got = await catalogue.get(name);
    } catch (err) {
      catalogue.delete(name);
      if (f.device.control.value === name) status.textContent = err.message;
      return;
    }
    if (f.device.control.value !== name) return;
    offer = got;
    startBtn.disabled = false;
    status.textContent = "";
    speedWanted = deviceDefaults(name).default_gait_speed || opts.default_gait_speed;
    refresh();
  };
  f.device.control.addEventListener("change", loadChoices);
  for (const k of ["scenario", "trajectory", "mode"]) f[k].control.addEventListener("change", () => refresh(f.scenario.control.value));
  f.device.wrap.classList.add("span2"); // device titles are long: two columns
  const status = h("p", { class: "form-status", role: "alert" });
  // not before the device's choices came (the selects would still offer what it withholds)
  const startBtn = h("button", { class: "btn btn-primary", type: "submit", disabled: true }, "Start session");
  // a refused plan: the reason in plain words (status), the engineering detail behind a toggle
  const refusal = h("details", { class: "refusal", hidden: true }, h("summary", {}, "Details"), h("pre", {}));
  const form = h(
    "form",
    { id: "new-session", novalidate: true, "aria-labelledby": "new-session-title" },
    h("div", { class: "grid4" }, Object.values(f).map((x) => x.wrap)),
    withheldBox,
    startBtn,
    status,
    refusal,
  );
  loadChoices();
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const v = Object.fromEntries(Object.entries(f).map(([k, x]) => [k, x.control.value]));
    const errors = {};
    if (!v.device) errors.device = "Choose a device.";
    const within = (p, raw) => raw !== "" && Number(raw) >= p.min && Number(raw) <= p.max;
    const g = Number(v.guidance_pct);
    if (!within(guidance, v.guidance_pct)) errors.guidance_pct = `${guidance.label} must be ${guidance.min}–${guidance.max} ${guidance.unit}.`;
    const r = Number(v.resistance);
    if (!within(resistance, v.resistance)) errors.resistance = `${resistance.label} must be ${resistance.min}–${resistance.max}.`;
    const d = Number(v.duration_s);
    if (!(Number.isInteger(d) && d >= 5 && d <= 7200)) errors.duration_s = "Duration must be a whole number of seconds, 5–7200.";
    const chosen = opts.modes.find((m) => m.name === v.mode);
    if (chosen?.needs_affected_side && patient.affected_side === "none") errors.mode = `${chosen.label.split(" (")[0]} mode needs an affected side.`;
    for (const [k, x] of Object.entries(f)) setFieldError(x, errors[k]);
    if (Object.keys(errors).length) {
      status.textContent = "Please correct the marked fields.";
      f[Object.keys(errors)[0]].control.focus();
      return;
    }
    if (!offer) {
      status.textContent = "Still checking what this device offers the patient…";
      return;
    }
    // Only the parameters the chosen mode has (passive is 100 % guidance by definition).
    const parameters = {};
    if (guidance.modes.includes(v.mode)) parameters.guidance_pct = g;
    const walks = opts.trajectories.find((t) => t.name === v.trajectory)?.uses_speed;
    if (walks) parameters.speed = v.speed;
    const chosenOffer = matching({ scenario: v.scenario, trajectory: v.trajectory, mode: v.mode, speed: walks ? v.speed : null })[0];
    if (chosenOffer?.belt_adapted) parameters.belt_adapted = true;
    parameters.scenario = v.scenario;
    if (resistance.modes.includes(v.mode)) parameters.resistance = r;
    status.textContent = "Starting…";
    refusal.hidden = true;
    try {
      const s = await api.post("sessions", {
        patient_id: patient.id,
        device: v.device,
        mode: v.mode,
        trajectory: v.trajectory,
        duration_s: d,
        parameters,
      });
      await api.post(`sessions/${s.id}/start`);
      location.hash = `#/sessions/${s.id}/live`;
    } catch (err) {
      const refused = Array.isArray(err.detail) ? err.detail.find((e) => e.type === "plan_refused") : null;
      status.textContent = refused ? refused.msg : err.message;
      if (refused?.details) {
        refusal.querySelector("pre").textContent = refused.details;
        refusal.hidden = false;
      }
    }
  });
  return h("section", { class: "card", "aria-labelledby": "new-session-title" }, h("h2", { id: "new-session-title" }, "New session"), form);
}

// -- report -------------------------------------------------------------------------------
const EXPORTS = [
  ["csv", "CSV"],
  ["parquet", "Parquet"],
  ["mot", "OpenSim .mot"],
  ["sto", "OpenSim .sto"],
  ["c3d", "C3D"],
  ["json", "Report JSON"],
];

async function renderReport(id) {
  let s;
  try {
    s = await api.get(`sessions/${id}`);
  } catch (err) {
    page(`Session ${id} report`, h("h1", {}, `Session ${id} report`), errorBox(err));
    return;
  }
  const body = h("div", { id: "report-body" }, h("p", { class: "muted", role: "status" }, "Preparing the report…"));
  page(
    `Session ${id} report`,
    h("div", { class: "row-between" }, h("h1", {}, `Session ${id} report`), h("a", { class: "btn", href: `#/patients/${s.patient_id}` }, "Back to patient")),
    h("section", { class: "card", "aria-labelledby": "exports-title" }, h("h2", { id: "exports-title" }, "Export"), h("div", { class: "export-bar" }, exportButtons(id))),
    body,
  );
  // The report is computed when the session's loop has ended: wait for it a little.
  let rep = null;
  for (let attempt = 0; attempt < 60 && location.hash === `#/sessions/${id}/report`; attempt++) {
    try {
      rep = await api.get(`sessions/${id}/report`);
      break;
    } catch (err) {
      if (err.status !== 404 && err.status !== 409) {
        body.replaceChildren(errorBox(err));
        return;
      }
      body.firstChild.textContent = `Preparing the report… (${err.message})`;
      await new Promise((r) => setTimeout(r, 1000));
    }
  }
  if (!rep) return;
  s = await api.get(`sessions/${id}`);
  let patient = null;
  try {
    patient = await api.get(`patients/${s.patient_id}`);
  } catch {
    patient = null; // the report stands without the name
  }
  const opts = await api.therapyOptions();
  const r = rep.report || {};
  const sm = r.summary || {};
  const gait = r.gait || {};
  const snap = s.plan_snapshot || {};
  // The mode the session ended in, when the therapist changed it live (e.g. passive → active-assist).
  const liveMode = s.parameters?.mode && s.parameters.mode !== snap.mode ? ` → ${s.parameters.mode}` : "";
  const cause = stopCause(s.events);
  const stoppedBy = s.status !== "estopped" ? null : cause?.kind === "fault" ? `Fault: ${cause.text}` : "Emergency stop (E-STOP pressed)";
  const kv = [
    ["Patient", patient ? patientName(patient) : `#${s.patient_id}`],
    ["Started", s.started_at ? new Date(s.started_at).toLocaleString() : "–"],
    ["Device", s.device],
    ["Mode", `${snap.mode ?? "–"}${liveMode}`],
    ["Trajectory", [snap.trajectory, snap.parameters?.speed, snap.parameters?.scenario].filter(Boolean).join(" · ") || "–"],
    ["Status", s.status],
    ...(stoppedBy ? [["Stopped by", stoppedBy]] : []),
    // the time the therapy ran; after a stop, the stop's ramp and hold are named apart
    ["Duration", Number.isFinite(r.stopped_at_s) && Number.isFinite(r.therapy_s)
      ? `${fmt(r.therapy_s, 1)} s (stopped at ${fmt(r.stopped_at_s, 1)} s, then ${fmt(r.duration_s - r.therapy_s, 1)} s stopping and holding)`
      : `${fmt(r.duration_s ?? s.summary?.duration_s, 1)} s`],
    ["Strides", sm.strides ?? "–"],
    ["Tracking error (RMS)", `${fmt(sm.tracking_rms_deg, 2)}°`],
    ["Tracking error (max)", `${fmt(sm.tracking_max_deg, 2)}°`],
    ["Device share of work", sm.assistance_fraction == null ? "–" : `${fmt(sm.assistance_fraction * 100, 0)} %`],
    ["Cadence", `${fmt(gait.cadence_steps_per_min, 1)} steps/min`],
    ["Stance symmetry index", fmt(gait.stance_symmetry_index, 3)],
    ["Mean guidance", `${fmt(r.guidance_pct?.mean, 0)} %`],
    // listed by reports that watched the tracking (passive / active-assist sessions)
    ...(r.tracking_warnings ? [["Tracking warnings", r.tracking_warnings.length]] : []),
  ];
  const joints = Object.entries(r.joints || {});
  // A sliding joint (full-7dof's knee displacement) is reported in mm, an angular one in degrees.
  const unitOf = (j) => ("rom_mm" in j ? ["mm", "_mm"] : ["°", "_deg"]);
  const jointTable = h(
    "table",
    { class: "table compact" },
    h("thead", {}, h("tr", {}, ["Joint", "Unit", "ROM", "Min", "Max", "Tracking RMS", "Tracking max"].map((t) => h("th", { scope: "col" }, t)))),
    h(
      "tbody",
      {},
      joints.map(([name, j]) => {
        const [unit, u] = unitOf(j);
        const cells = ["rom", "q_min", "q_max", "tracking_rms", "tracking_max"].map((k) => h("td", {}, fmt(j[k + u], 1)));
        return h("tr", {}, h("th", { scope: "row" }, humanise(name)), h("td", {}, unit), cells);
      }),
    ),
  );
  const warnings = r.tracking_warnings || [];
  const warningList = warnings.length
    ? h(
        "ul",
        { class: "warning-list" },
        warnings.map((w) =>
          h("li", {}, `${humanise(w.joint)}: ${fmt(w.error_max_deg, 1)}° off its reference at worst, for ${fmt(w.duration_s, 1)} s from ${fmt(w.t_s, 1)} s (warning above ${fmt(w.threshold_deg, 0)}° for more than ${fmt(w.hold_s, 1)} s)`),
        ),
      )
    : null;
  const charts = h("div", { class: "charts-grid" });
  body.replaceChildren(
    h("section", { class: "card", "aria-labelledby": "summary-title" }, h("h2", { id: "summary-title" }, "Summary"), h("dl", { class: "details" }, kv.map(([k, v]) => [h("dt", {}, k), h("dd", {}, String(v))]))),
    h("section", { class: "card", "aria-labelledby": "charts-title" }, h("h2", { id: "charts-title" }, "Per stride"), charts),
    h("section", { class: "card", "aria-labelledby": "joints-title" }, h("h2", { id: "joints-title" }, "Joints"), jointTable),
    ...(warningList
      ? [h("section", { class: "card", "aria-labelledby": "warnings-title", id: "tracking-warnings" }, h("h2", { id: "warnings-title" }, "Tracking warnings"), warningList)]
      : []),
  );
  renderStrideCharts(charts, r.strides || [], opts.gait_joints);
}

function renderStrideCharts(el, strides, gaitJoints) {
  if (!strides.length) {
    el.append(h("p", { class: "muted" }, "No complete strides in this session."));
    return;
  }
  for (const side of ["left", "right"]) {
    const rows = strides.filter((x) => x.side === side);
    if (!rows.length) continue;
    const xs = rows.map((x) => x.index + 1);
    const gait = new RegExp(`(${jointsPattern(gaitJoints)})\\.rom_deg$`);
    const romKeys = Object.keys(rows[0]).filter((k) => gait.test(k));
    const box = h("div", { class: "chart" });
    el.append(box);
    staticChart(box, {
      title: `${humanise(side)} leg: range of motion per stride`,
      xLabel: "stride",
      unit: "°",
      xs,
      series: romKeys.map((k, i) => ({ label: humanise(k.split(".")[0].replace(`${side}_`, "")), values: rows.map((x) => x[k]), color: paletteColor(i) })),
    });
    const trKeys = Object.keys(rows[0]).filter((k) => /tracking_rms_deg$/.test(k));
    if (trKeys.length) {
      const box2 = h("div", { class: "chart" });
      el.append(box2);
      staticChart(box2, {
        title: `${humanise(side)} leg: tracking error per stride`,
        xLabel: "stride",
        unit: "° RMS",
        xs,
        series: trKeys.map((k, i) => ({ label: humanise(k.split(".")[0].replace(`${side}_`, "")), values: rows.map((x) => x[k]), color: paletteColor(i) })),
      });
    }
  }
}

function exportButtons(id) {
  return EXPORTS.map(([fmtName, label]) =>
    h(
      "button",
      {
        class: "btn",
        type: "button",
        "data-format": fmtName,
        onclick: async (ev) => {
          const btn = ev.currentTarget;
          btn.disabled = true;
          try {
            const name = await api.download(`sessions/${id}/export`, { format: fmtName }, `session-${id}.${fmtName}`);
            toast(`Downloaded ${name}`);
          } catch (err) {
            toast(`Export failed: ${err.message}`, "error");
          } finally {
            btn.disabled = false;
          }
        },
      },
      `Download ${label}`,
    ),
  );
}

// -- staying logged in --------------------------------------------------------------------
// Bearer tokens are short-lived. A live session must never lose the right to e-stop: the token
// is refreshed before it runs out; if that fails the therapist is asked for the password again,
// in place (no navigation).
function reloginDialog() {
  if (document.getElementById("relogin")) return;
  const pass = field("Password", { name: "relogin-password", type: "password", autocomplete: "current-password" });
  const status = h("p", { class: "form-status", role: "alert" });
  const form = h(
    "form",
    { id: "relogin", class: "relogin", role: "dialog", "aria-modal": "false", "aria-labelledby": "relogin-title", novalidate: true },
    h("h2", { id: "relogin-title" }, "Your login expires soon"),
    h("p", {}, `Enter the password of ${api.lastUsername() || "your account"} to stay logged in. The session keeps running.`),
    pass.wrap,
    h("div", { class: "button-row" }, h("button", { class: "btn btn-primary", type: "submit" }, "Stay logged in")),
    status,
  );
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    try {
      await api.login(api.lastUsername(), pass.control.value);
      form.remove();
      toast("Still logged in.");
    } catch (err) {
      status.textContent = err.status === 401 ? "Wrong password." : err.message;
    }
  });
  document.body.append(form);
  pass.control.focus();
}

let refreshing = false;
setInterval(async () => {
  if (!api.token() || refreshing) return;
  const left = api.tokenLeftMs();
  if (left < 180_000 && left > 30_000 && !document.getElementById("relogin")) {
    refreshing = true;
    const ok = await api.refreshToken();
    refreshing = false;
    if (ok) return;
  }
  if (api.tokenLeftMs() < 120_000 && api.lastUsername()) reloginDialog();
}, 5_000);

// -- router -------------------------------------------------------------------------------
async function route() {
  if (cleanup) {
    cleanup();
    cleanup = null;
  }
  const hash = location.hash || "#/patients";
  if (!api.token()) {
    if (hash !== "#/login") sessionStorage.setItem("exoclinic.next", hash);
    renderLogin();
    return;
  }
  if (!me) await loadMe();
  let m;
  try {
    if (hash === "#/login") renderLogin();
    else if (hash === "#/patients") await renderPatients();
    else if ((m = /^#\/patients\/(\d+)$/.exec(hash))) await renderPatient(Number(m[1]));
    else if ((m = /^#\/sessions\/(\d+)\/live$/.exec(hash))) cleanup = await renderLive(main, Number(m[1]), page);
    else if ((m = /^#\/sessions\/(\d+)\/report$/.exec(hash))) await renderReport(Number(m[1]));
    else page("Not found", h("h1", {}, "Page not found"), h("a", { href: "#/patients" }, "Go to patients"));
  } catch (err) {
    page("Error", errorBox(err));
  }
}

window.addEventListener("hashchange", route);
window.addEventListener("exo:unauthorized", () => {
  me = null;
  document.getElementById("whoami").textContent = "";
  document.getElementById("logout").hidden = true;
  if (location.hash !== "#/login") location.hash = "#/login";
  else route();
});
document.getElementById("logout").addEventListener("click", () => {
  api.setToken(null);
  me = null;
  document.getElementById("whoami").textContent = "";
  document.getElementById("logout").hidden = true;
  location.hash = "#/login";
});
route();
