// The one door to the server: the only module that calls fetch, opens event streams or sockets.
// Every failure becomes an ApiError whose message a person can read (never raw JSON).

export const API = "/api/v1";
const CSRF_COOKIE = "exotune_csrf";

export class ApiError extends Error {
  constructor(status, message, { retryAfterS = null, detail = null } = {}) {
    super(message);
    this.name = "ApiError";
    this.status = status;          // 0: the server could not be reached
    this.retryAfterS = retryAfterS;
    this.detail = detail;
  }
}

function cookie(name) {
  for (const part of document.cookie.split(";")) {
    const [key, ...rest] = part.trim().split("=");
    if (key === name) return decodeURIComponent(rest.join("="));
  }
  return null;
}

function readable(status, body, fallback) {
  const detail = body && typeof body === "object" ? body.detail : null;
  if (typeof detail === "string" && detail) return detail;
  if (Array.isArray(detail)) {
    return detail.map((d) => (d && d.msg ? d.msg : String(d))).join("; ");
  }
  if (status === 0) return fallback;
  if (status >= 500) return `The server had a problem (${status}); try again in a moment.`;
  return fallback || `The request failed (${status}).`;
}

function url(path, query) {
  const full = new URL(path.startsWith("/") && !path.startsWith(API) ? API + path : path,
    window.location.origin);
  for (const [key, value] of Object.entries(query || {})) {
    if (value === undefined || value === null || value === "") continue;
    if (Array.isArray(value)) value.forEach((v) => full.searchParams.append(key, v));
    else full.searchParams.set(key, value);
  }
  return full.pathname + full.search;
}

/** Call the API; resolve to {data, headers, status} (data: parsed JSON, null for 204/304). */
export async function requestFull(method, path, { body, query, headers = {}, signal, form } = {}) {
  const init = { method, headers: { Accept: "application/json", ...headers }, signal,
    credentials: "same-origin" };
  if (method !== "GET" && method !== "HEAD") {
    const csrf = cookie(CSRF_COOKIE);
    if (csrf) init.headers["X-CSRF-Token"] = csrf;
  }
  if (form) {
    init.body = form;  // FormData: the browser sets the multipart Content-Type
  } else if (body !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(body);
  }
  let response;
  try {
    response = await fetch(url(path, query), init);
  } catch (err) {
    if (err && err.name === "AbortError") throw err;
    throw new ApiError(0, "The server cannot be reached: check the network connection (Wi-Fi) "
      + "and that exotune is running.");
  }
  let data = null;
  const type = response.headers.get("content-type") || "";
  if (response.status !== 204) {
    if (type.includes("json")) {
      try {
        data = await response.json();
      } catch (err) {
        // The body broke off (the page left, the connection dropped): not an empty answer.
        if (err && err.name === "AbortError") throw err;
        if (signal && signal.aborted) throw new DOMException("The request was aborted.", "AbortError");
        if (response.ok) {
          throw new ApiError(0, "The server's answer was cut off: check the network connection "
            + "and try again.");
        }
        data = null;
      }
    } else {
      data = await response.text();
    }
  }
  if (!response.ok && response.status !== 304) {
    const retry = Number(response.headers.get("retry-after"));
    const error = new ApiError(response.status, readable(response.status, data, response.statusText),
      { retryAfterS: Number.isFinite(retry) && retry > 0 ? retry : null, detail: data });
    if (response.status === 401 && !path.endsWith("/auth/login")) {
      window.dispatchEvent(new CustomEvent("exotune:unauthorized", { detail: error }));
    }
    throw error;
  }
  return { data, headers: response.headers, status: response.status };
}

/** Call the API; resolve to the parsed JSON body (null for 204), reject with an ApiError. */
export async function request(method, path, options = {}) {
  return (await requestFull(method, path, options)).data;
}

export const get = (path, query, options = {}) => request("GET", path, { ...options, query });
export const post = (path, body, options = {}) => request("POST", path, { ...options, body });
export const patch = (path, body, options = {}) => request("PATCH", path, { ...options, body });
export const put = (path, body, options = {}) => request("PUT", path, { ...options, body });
export const del = (path, options = {}) => request("DELETE", path, options);

/** Open a server-sent event stream; `handlers` maps event names to callbacks of parsed data. */
export function events(path, handlers, { onError } = {}) {
  const source = new EventSource(url(path), { withCredentials: true });
  for (const [name, handler] of Object.entries(handlers)) {
    source.addEventListener(name, (event) => {
      let data = null;
      try { data = JSON.parse(event.data); } catch { data = event.data; }
      handler(data);
    });
  }
  if (onError) source.onerror = onError;
  return source;
}

/** Open a WebSocket to an API path (same origin; the session cookie authenticates it). */
export function socket(path) {
  const scheme = window.location.protocol === "https:" ? "wss:" : "ws:";
  return new WebSocket(`${scheme}//${window.location.host}${url(path)}`);
}

/** Estimate the server clock: offset_s = server − browser, from the exchange with least delay. */
export async function estimateClock(rounds = 5) {
  let best = null;
  for (let i = 0; i < rounds; i += 1) {
    const sent = Date.now() / 1000;
    const body = await get("/time");
    const received = Date.now() / 1000;
    const rtt = received - sent;
    const offset = body.server_time_s - (sent + received) / 2;
    if (best === null || rtt < best.rtt_s) best = { offset_s: offset, rtt_s: rtt };
  }
  return { ...best, estimated_at: Date.now() / 1000 };
}

export const login = (email, password) => post("/auth/login", { email, password });
export const logout = () => post("/auth/logout");
export const me = () => get("/auth/me");
export const changePassword = (currentPassword, newPassword) => post("/auth/password",
  { current_password: currentPassword, new_password: newPassword });
