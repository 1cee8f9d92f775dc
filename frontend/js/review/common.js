// Small helpers shared by the trial review's modules (views/trial.js and js/review/*.js).
// Times on the review page count from the trial's start (state.origin, server time; for a live
// trial the moment it was started, as on the live page).

import { MODES, h } from "../dom.js";

export const sec = (t) => `${t.toFixed(2)} s`;
export const signed = (t) => `${t >= 0 ? "+" : "−"}${Math.abs(t).toFixed(2)} s`;
export const isAbort = (err) => err && err.name === "AbortError";
export const round6 = (t) => Math.round(t * 1e6) / 1e6;
export const modeName = (mode) => (MODES[mode] ? MODES[mode].label.toLowerCase() : "no mode");

/** A label's time on the plot: corrected time from the trial's start, plus a nudge not yet sent. */
export function plotTime(state, label) {
  return label.corrected_t_s - state.origin
    + (state.pending && state.pending.id === label.id ? state.pending.delta : 0);
}

/** A mode chooser (name and key letter of each mode). */
export function modeSelect(hookName, value, label) {
  return h("select", { hook: hookName, "aria-label": label },
    Object.entries(MODES).map(([mode, meta]) =>
      h("option", { value: mode, selected: mode === value }, `${meta.label} (${meta.key})`)));
}
