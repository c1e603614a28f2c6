// Tiny DOM helpers: build elements without innerHTML (no injection from API data).

export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k === "class") el.className = v;
    else if (k === "text") el.textContent = v;
    else if (k.startsWith("on") && typeof v === "function") el.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(el.dataset, v);
    else if (v === true) el.setAttribute(k, "");
    else el.setAttribute(k, String(v));
  }
  for (const c of children.flat(Infinity)) {
    if (c === undefined || c === null || c === false) continue;
    el.append(c instanceof Node ? c : document.createTextNode(String(c)));
  }
  return el;
}

export function clear(el) {
  while (el.firstChild) el.firstChild.remove();
  return el;
}

export function fmt(v, digits = 1) {
  if (v === null || v === undefined || Number.isNaN(v)) return "–";
  if (typeof v === "number") {
    const text = v.toFixed(digits);
    return /^-0(\.0+)?$/.test(text) ? text.slice(1) : text; // "-0.0" (a tiny negative) reads as 0.0
  }
  return String(v);
}

export function deg(rad) {
  return (rad * 180) / Math.PI;
}

export function humanise(name) {
  return String(name).replaceAll("_", " ").replace(/^\w/, (c) => c.toUpperCase());
}

let toastTimer = null;
export function toast(message, kind = "info") {
  const el = document.getElementById("toast");
  if (!el) return;
  el.textContent = message;
  el.dataset.kind = kind;
  el.classList.add("show");
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => el.classList.remove("show"), 4000);
}

// A labelled form field; `input` attributes go to the control. Returns {wrap, control, error}.
export function field(label, attrs, { hint, options } = {}) {
  const id = attrs.id || `f-${attrs.name}`;
  const control = options
    ? h(
        "select",
        { ...attrs, id },
        options.map((o) =>
          h("option", { value: o.value ?? o, selected: o.selected }, o.label ?? o),
        ),
      )
    : h("input", { ...attrs, id });
  const error = h("span", { class: "field-error", id: `${id}-error`, "aria-live": "polite" });
  const hintEl = hint ? h("span", { class: "hint", id: `${id}-hint` }, hint) : null;
  control.setAttribute("aria-describedby", [hintEl ? `${id}-hint` : "", `${id}-error`].join(" ").trim());
  const wrap = h("div", { class: "field" }, h("label", { for: id }, label), control, hintEl, error);
  return { wrap, control, error };
}

export function setFieldError(f, message) {
  f.error.textContent = message || "";
  if (message) f.control.setAttribute("aria-invalid", "true");
  else f.control.removeAttribute("aria-invalid");
}

// A server's 422 under the form's own fields: each {loc: ["body", name], msg} whose name is a
// field of `fields` goes to that field (pydantic's "Value error, " prefix dropped). Returns the
// messages that belong to no field (for the form's status line).
export function showServerErrors(fields, err) {
  const rest = [];
  const items = Array.isArray(err?.detail) ? err.detail : [];
  for (const e of items) {
    const name = (e.loc || []).filter((x) => x !== "body")[0];
    const msg = String(e.msg || e).replace(/^Value error, /, "");
    if (name in fields) setFieldError(fields[name], msg);
    else rest.push(name ? `${name}: ${msg}` : msg);
  }
  if (!items.length) rest.push(err?.message || String(err));
  return rest;
}
