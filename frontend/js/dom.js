// DOM helpers shared by every view: element building, banners, empty states, tables, modes.
// Tests find elements by data-hook attributes (listed in docs/frontend.md), never by text or CSS.

/** Build an element: h("button", {class: "primary", onclick}, "Save"). Strings become text. */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs || {})) {
    if (value === undefined || value === null || value === false) continue;
    if (key.startsWith("on") && typeof value === "function") {
      el.addEventListener(key.slice(2).toLowerCase(), value);
    } else if (key === "class") {
      el.className = value;
    } else if (key === "hook") {
      el.dataset.hook = value;
    } else if (key === "dataset") {
      Object.assign(el.dataset, value);
    } else if (key === "style" && typeof value === "object") {
      Object.assign(el.style, value);
    } else if (value === true) {
      el.setAttribute(key, "");
    } else if (key in el && typeof value !== "string") {
      el[key] = value;
    } else {
      el.setAttribute(key, String(value));
    }
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const child of children.flat(Infinity)) {
    if (child === undefined || child === null || child === false) continue;
    el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
}

/** Replace an element's children. */
export function replace(el, ...children) {
  el.replaceChildren();
  append(el, children);
  return el;
}

/** The first element with data-hook=name inside root (default: the document). */
export function hook(name, root = document) {
  return root.querySelector(`[data-hook="${name}"]`);
}

const bannerRegion = () => hook("banner");

/** Show a message above the page: kind is "error", "info" or "ok". Returns its element. */
export function banner(message, kind = "error", { timeoutMs = kind === "ok" ? 6000 : 0 } = {}) {
  const region = bannerRegion();
  const close = h("button", { type: "button", "aria-label": "Dismiss message" }, "Dismiss");
  const el = h("div", { class: `banner ${kind}`, hook: `banner-${kind}` },
    h("span", { hook: "banner-text" }, message), close);
  close.addEventListener("click", () => el.remove());
  region.append(el);
  if (timeoutMs) setTimeout(() => el.remove(), timeoutMs);
  return el;
}

/** Remove every message. */
export function clearBanners() {
  bannerRegion().replaceChildren();
}

/** Show an error (an ApiError's readable message, or a generic sentence). */
export function showError(err, context = "") {
  if (err && err.name === "AbortError") return null;
  const text = err && err.message ? err.message : "Something went wrong.";
  console.warn(context || "exotune error", err);
  return banner(context ? `${context}: ${text}` : text, "error");
}

/** An empty state that says what to do next. */
export function empty(title, next, ...actions) {
  return h("div", { class: "empty", hook: "empty" }, h("strong", {}, title), h("p", {}, next),
    actions.length ? h("div", { class: "row", style: { justifyContent: "center" } }, actions) : null);
}

/** A table from column specs {label, value(row) → Node|string, num?} and rows. */
export function table(columns, rows, { hookName = "table", rowHook, caption } = {}) {
  return h("table", { class: "data", hook: hookName },
    caption ? h("caption", { class: "muted small" }, caption) : null,
    h("thead", {}, h("tr", {}, columns.map((c) =>
      h("th", { scope: "col", class: c.num ? "num" : null }, c.label)))),
    h("tbody", {}, rows.map((row) => h("tr", rowHook ? { dataset: rowHook(row) } : {},
      columns.map((c) => h("td", { class: c.num ? "num" : null }, c.value(row)))))));
}

export const MODES = {
  walk: { label: "Walk", key: "W" },
  sit: { label: "Sit", key: "S" },
  stair_ascent: { label: "Stair ascent", key: "A" },
  stair_descent: { label: "Stair descent", key: "D" },
};
export const MODE_COLORS = {
  walk: "#0072b2", sit: "#e69f00", stair_ascent: "#009e73", stair_descent: "#cc79a7",
};
export const TRANSITIONS = ["W-S", "S-W", "W-SA", "SA-W", "W-SD", "SD-W"];
export const PAIRS = ["W-S/S-W", "W-SA/SA-W", "W-SD/SD-W"];

/** A mode chip: colour swatch (with a pattern) and the mode's name. */
export function modeChip(mode) {
  const meta = MODES[mode];
  return h("span", { class: `mode mode-${mode}` }, meta ? meta.label : String(mode ?? "—"));
}

/** A status badge: kind ok|warn|bad|neutral. */
export function badge(text, kind = "neutral") {
  return h("span", { class: `badge ${kind}` }, text);
}

/** "2026-12-14 18:07" in the browser's zone from an ISO string (— when empty). */
export function when(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  const pad = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} `
    + `${pad(d.getHours())}:${pad(d.getMinutes())}`;
}

/** "14:03:27" in the browser's zone from an ISO string (— when empty). */
export function timeOfDay(iso) {
  if (!iso) return "—";
  const d = new Date(iso);
  return [d.getHours(), d.getMinutes(), d.getSeconds()].map((n) => String(n).padStart(2, "0")).join(":");
}

/** "12 s ago", "3 min ago" … from an ISO string. */
export function ago(iso, nowMs = Date.now()) {
  if (!iso) return "never";
  const s = Math.max(0, Math.round((nowMs - new Date(iso).getTime()) / 1000));
  if (s < 60) return `${s} s ago`;
  if (s < 3600) return `${Math.round(s / 60)} min ago`;
  if (s < 86400) return `${Math.round(s / 3600)} h ago`;
  return `${Math.round(s / 86400)} d ago`;
}

/** A percentage from a 0–1 fraction (— for null). */
export function pct(fraction, digits = 1) {
  return fraction === null || fraction === undefined || Number.isNaN(fraction)
    ? "—" : `${(100 * fraction).toFixed(digits)} %`;
}

/** Disable a button while an async action runs; its label says what is happening. */
export async function busy(button, label, action) {
  const before = button.textContent;
  button.disabled = true;
  button.setAttribute("aria-busy", "true");
  button.textContent = label;
  try {
    return await action();
  } finally {
    button.disabled = false;
    button.removeAttribute("aria-busy");
    button.textContent = before;
  }
}

/** A labelled form control: label text + control (+ optional hint). */
export function field(text, control, hint) {
  return h("label", {}, text, control, hint ? h("span", { class: "muted small" }, hint) : null);
}
