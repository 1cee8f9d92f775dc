// Helpers shared by the live page's modules (views/live.js and js/live/*.js): the running
// trial remembered in this browser, time formatting, and the page's inline message banner.

import { h } from "../dom.js";

const TRIAL_KEY = "exotune.live.trial.v1";

/** The trial this browser was recording ({trial_id, session_id, subject_id, device_id}) or null. */
export function readStored() {
  try { return JSON.parse(window.localStorage.getItem(TRIAL_KEY) || "null"); } catch { return null; }
}

/** Remember the running trial (or forget it with null). */
export function writeStored(value) {
  try {
    if (value) window.localStorage.setItem(TRIAL_KEY, JSON.stringify(value));
    else window.localStorage.removeItem(TRIAL_KEY);
  } catch { /* the outbox reports storage trouble */ }
}

export const secs = (value, digits = 2) => `${value.toFixed(digits)} s`;

/** The page state's trial is recording (labels and the live stream belong to it). */
export const recording = (s) => s.trial && s.trial.status === "recording";

/** A banner for the page's notice area (hook live-message), with optional action buttons. */
export function message(text, kind = "error", ...actions) {
  return h("div", { class: `banner ${kind} live-message`, hook: "live-message", role: "alert" },
    h("span", {}, text), actions.length ? h("span", { class: "row" }, actions) : null);
}
