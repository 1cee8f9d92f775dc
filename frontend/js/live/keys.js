// The keys of the four mode buttons on the live page: W S A D unless this browser's observer
// chose others (a keyboard layout, a foot pedal or a clicker that sends other keys). Kept in
// this browser only; Backspace and Ctrl/Cmd+Z stay the undo keys (js/live/labels.js).

import { MODES } from "../dom.js";

const KEYS_KEY = "exotune.live.keys.v1";

/** The default key per mode (lower case), as printed on the buttons (dom.js MODES). */
export const DEFAULT_KEYS = Object.fromEntries(
  Object.entries(MODES).map(([mode, meta]) => [mode, meta.key.toLowerCase()]));

/** Why `keys` ({mode: key}) cannot be the mode keys, or null: one letter or digit each, all different. */
export function keysProblem(keys) {
  const seen = new Map();
  for (const [mode, meta] of Object.entries(MODES)) {
    const key = String(keys[mode] ?? "").trim().toLowerCase();
    if (!/^[\p{L}\p{N}]$/u.test(key)) {
      return `${meta.label}: type one letter or digit (Backspace and Ctrl+Z are the undo keys).`;
    }
    if (seen.has(key)) return `${seen.get(key)} and ${meta.label} both have the key ${key.toUpperCase()}: give each mode its own.`;
    seen.set(key, meta.label);
  }
  return null;
}

/** This browser's keys ({mode: lower-case key}); the defaults when none or unusable are kept. */
export function readKeys() {
  try {
    const kept = JSON.parse(window.localStorage.getItem(KEYS_KEY) || "null");
    if (kept && typeof kept === "object" && keysProblem(kept) === null) {
      return Object.fromEntries(Object.keys(MODES).map((m) => [m, kept[m].trim().toLowerCase()]));
    }
  } catch { /* unreadable: the defaults */ }
  return { ...DEFAULT_KEYS };
}

/** Keep `keys` (already checked with keysProblem) for this browser; the defaults forget them. */
export function writeKeys(keys) {
  const same = Object.keys(MODES).every((m) => keys[m] === DEFAULT_KEYS[m]);
  try {
    if (same) window.localStorage.removeItem(KEYS_KEY);
    else window.localStorage.setItem(KEYS_KEY, JSON.stringify(keys));
  } catch { /* private mode: the keys hold until the page is left */ }
}

/** "W S A D" in the modes' order, for hints. */
export const keyList = (keys) => Object.keys(MODES).map((m) => keys[m].toUpperCase()).join(" ");
