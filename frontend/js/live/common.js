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

/** Seconds without a chunk that make a stall: a streaming device sends one every 0.1 s. */
export const STALL_S = 3;

/** Seconds since the last chunk came (or the socket said hello, before any); 0 before both. */
export function dataGapS(s) {
  const since = s.lastChunkAt || s.wsOpenedAt;
  return since ? (Date.now() - since) / 1000 : 0;
}

/** Now on the server's clock (the offset the status strip measured), in epoch seconds. */
export const serverNowS = (s) => Date.now() / 1000 + (s.clock ? s.clock.offset_s : 0);

/** Seconds since the trial started, until it stopped (the label list's time base). */
export function trialElapsedS(s) {
  const t = s.trial;
  const until = t.stopped_at ? Date.parse(t.stopped_at) / 1000 : serverNowS(s);
  return Math.max(0, until - Date.parse(t.started_at) / 1000);
}

/** 83.46 → "1:23" (or "1:23.4" with tenths). */
export function mmss(seconds, tenths = false) {
  const whole = tenths ? Math.floor(seconds * 10) / 10 : Math.floor(seconds);
  const rest = whole % 60;
  const shown = tenths ? rest.toFixed(1).padStart(4, "0") : String(rest).padStart(2, "0");
  return `${Math.floor(whole / 60)}:${shown}`;
}

/** A banner for the page's notice area (hook live-message), with optional action buttons. */
export function message(text, kind = "error", ...actions) {
  return h("div", { class: `banner ${kind} live-message`, hook: "live-message", role: "alert" },
    h("span", {}, text), actions.length ? h("span", { class: "row" }, actions) : null);
}
