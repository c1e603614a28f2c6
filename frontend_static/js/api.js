// The REST API of the backend (/api/v1), with the bearer token kept for this tab only.

export const API = "/api/v1";
const TOKEN_KEY = "exoclinic.token";

export class ApiError extends Error {
  constructor(status, message, detail = null) {
    super(message);
    this.status = status;
    this.detail = detail; // the body's `detail` (a 422's list of {loc, msg}), for the forms
  }
}

export function token() {
  return sessionStorage.getItem(TOKEN_KEY);
}

export function setToken(value, expiresInS) {
  if (value) sessionStorage.setItem(TOKEN_KEY, value);
  else sessionStorage.removeItem(TOKEN_KEY);
  if (value && expiresInS) sessionStorage.setItem(`${TOKEN_KEY}.exp`, String(Date.now() + expiresInS * 1000));
  if (!value) sessionStorage.removeItem(`${TOKEN_KEY}.exp`);
}

// Milliseconds until the bearer token expires (Infinity when unknown).
export function tokenLeftMs() {
  const exp = Number(sessionStorage.getItem(`${TOKEN_KEY}.exp`));
  return exp ? exp - Date.now() : Infinity;
}

function detailText(body, status) {
  if (!body) return `HTTP ${status}`;
  const d = body.detail ?? body.message ?? body;
  if (typeof d === "string") return d;
  if (Array.isArray(d)) {
    return d
      .map((e) => {
        const loc = (e.loc || []).filter((x) => x !== "body").join(".");
        return loc ? `${loc}: ${e.msg || e}` : `${e.msg || e}`;
      })
      .join("; ");
  }
  return JSON.stringify(d);
}

export async function request(method, path, { json, form, query, raw } = {}) {
  const headers = {};
  const t = token();
  if (t) headers.Authorization = `Bearer ${t}`;
  let body;
  if (json !== undefined) {
    headers["Content-Type"] = "application/json";
    body = JSON.stringify(json);
  } else if (form !== undefined) {
    body = new URLSearchParams(form);
  }
  let url = path.startsWith("/") ? path : `${API}/${path}`;
  if (query) {
    const q = new URLSearchParams();
    for (const [k, v] of Object.entries(query)) {
      if (v !== undefined && v !== null && v !== "") q.set(k, v);
    }
    if ([...q].length) url += `?${q}`;
  }
  const res = await fetch(url, { method, headers, body, credentials: "same-origin" });
  if (res.status === 401 && !path.startsWith("auth/")) {
    setToken(null);
    window.dispatchEvent(new CustomEvent("exo:unauthorized"));
  }
  if (!res.ok) {
    let parsed = null;
    try {
      parsed = await res.json();
    } catch {
      parsed = null;
    }
    throw new ApiError(res.status, detailText(parsed, res.status), parsed?.detail ?? null);
  }
  if (raw) return res;
  if (res.status === 204) return null;
  const type = res.headers.get("Content-Type") || "";
  return type.includes("json") ? res.json() : res.text();
}

// A fresh token for the current one (POST /auth/refresh); false when it cannot be refreshed.
export async function refreshToken() {
  try {
    const tok = await request("POST", "auth/refresh");
    setToken(tok.access_token, tok.expires_in);
    return true;
  } catch {
    return false;
  }
}

export function lastUsername() {
  return sessionStorage.getItem(`${TOKEN_KEY}.user`) || "";
}

export const get = (path, query) => request("GET", path, { query });
export const post = (path, json) => request("POST", path, { json });
export const patch = (path, json) => request("PATCH", path, { json });

// The therapy's shared lists (modes, trajectories, gait speeds, scenarios, gait joints,
// parameter ranges with units): GET /therapy/options, fetched once per page load.
let therapyOptionsPromise = null;
export function therapyOptions() {
  if (!therapyOptionsPromise) {
    therapyOptionsPromise = get("therapy/options").catch((err) => {
      therapyOptionsPromise = null; // a failed fetch is tried again next time
      throw err;
    });
  }
  return therapyOptionsPromise;
}

export async function login(username, password) {
  const tok = await request("POST", "auth/token", {
    form: { username, password, grant_type: "password" },
  });
  setToken(tok.access_token, tok.expires_in);
  sessionStorage.setItem(`${TOKEN_KEY}.user`, username);
  return tok;
}

// Download a file the API serves behind the bearer token (exports).
export async function download(path, query, fallbackName) {
  const res = await request("GET", path, { query, raw: true });
  const blob = await res.blob();
  const cd = res.headers.get("Content-Disposition") || "";
  const m = /filename\*?=(?:UTF-8'')?"?([^";]+)"?/i.exec(cd);
  const name = m ? decodeURIComponent(m[1]) : fallbackName;
  const a = document.createElement("a");
  a.href = URL.createObjectURL(blob);
  a.download = name;
  document.body.appendChild(a);
  a.click();
  setTimeout(() => {
    URL.revokeObjectURL(a.href);
    a.remove();
  }, 1000);
  return name;
}
