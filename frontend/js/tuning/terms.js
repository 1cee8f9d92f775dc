// The tuning vocabulary, as every page names and shows it: the three methods, the threshold
// pairs (and "all" of them), a threshold's unit and value, an accuracy, false switches per minute
// and seconds in a wrong mode, the verdict on unseen trials, and the badges of a threshold set's
// and a tuning job's status. Used by the subject and job pages and js/tuning/.

import { badge, h } from "../dom.js";

/** The three tuning methods, as the form and the job page name and explain them. */
export const METHODS = {
  sba: { label: "SBA — statistics-based scaling",
    short: "SBA",
    explain: "Scales the population thresholds by this subject's ICF mean ± std at the "
      + "transitions; instant, no search." },
  bo: { label: "BO — Bayesian optimization",
    short: "BO",
    explain: "A Gaussian-process model of the error J picks each next threshold pair to try; "
      + "finds a good pair in about 30 evaluations." },
  gsa: { label: "GSA — grid search",
    short: "GSA",
    explain: "Evaluates J on the full grid over the search space (2.5° steps, 10 deg/s for sit); "
      + "slowest, the exhaustive reference." },
};

/** A method's short name ("BO"), or the value itself for one this page does not know. */
export const methodShort = (method) => (METHODS[method] ? METHODS[method].short : method);

/** The pair value of a job that tunes the three pairs one after another. */
export const ALL_PAIRS = "all";

/** How a job's pair reads in a sentence ("all" is the three, one after another). */
export function pairLabel(pair) {
  return pair === ALL_PAIRS ? "all three pairs" : pair;
}

const SET_KIND = { proposed: "warn", approved: "ok", superseded: "neutral", rejected: "bad" };
const JOB_KIND = { queued: "neutral", running: "neutral", succeeded: "ok", failed: "bad",
  cancelled: "neutral" };

/** The unit of a transition's threshold: ICF-3 (θ̇) for the sit pair, angles otherwise. */
export function unitOf(transition) {
  return transition === "W-S" || transition === "S-W" ? "deg/s" : "deg";
}

/** A threshold value with two decimals (— when missing). */
export function num(value, digits = 2) {
  return value === null || value === undefined || Number.isNaN(Number(value))
    ? "—" : Number(value).toFixed(digits);
}

export function setBadge(status) {
  return badge(status, SET_KIND[status] || "neutral");
}

export function jobBadge(status) {
  return badge(status === "running" ? "running…" : status, JOB_KIND[status] || "neutral");
}

/** A 0–100 accuracy from a job result or set metrics as text ("66.7 %"). */
export function percent(value) {
  return value === null || value === undefined ? "—" : `${Number(value).toFixed(1)} %`;
}

/** False switches per minute of labelled time as text ("0.63 per min"; — when unknown). */
export function perMinute(value) {
  return value === null || value === undefined ? "—" : `${Number(value).toFixed(2)} per min`;
}

/** Seconds as text ("3.7 s"; — when unknown). */
export function secondsText(value) {
  return value === null || value === undefined ? "—" : `${Number(value).toFixed(1)} s`;
}

/** Where a verdict was proven, in words (its `basis`). */
export const PROOF_BASIS = {
  "evaluation trials": "on the evaluation trials",
  "leave-one-trial-out": "on held-out trials (leave-one-trial-out)",
  "labelled trials": "on the subject's labelled trials",
  "live trials": "on the live trials it did not train on",
  none: "on no unseen trial",
};

/**
 * The verdict on unseen trials (a job result's `proof`, or a set's `metrics`): a badge that says
 * offered or not offered, and the sentence why. Null when there is no verdict (older jobs,
 * manual sets).
 */
export function verdictLine(offered, reason, hookName) {
  if (offered === null || offered === undefined) return null;
  return h("p", { class: `verdict ${offered ? "offered" : "not-offered"}`, hook: hookName,
    dataset: { offered: String(Boolean(offered)) } },
  badge(offered ? "offered" : "not offered", offered ? "ok" : "bad"), " ",
  h("span", { hook: `${hookName}-reason` }, reason || ""));
}

/**
 * What the device runs over every labelled trial (docs/api.md "Accuracy"), with what the user
 * feels of the same replay: its false switches and its time in a wrong mode.
 */
export function accuracyText(a) {
  if (!a || a.accuracy === null || a.accuracy === undefined) return null;
  const switches = `${a.false_switches} false switch${a.false_switches === 1 ? "" : "es"}`;
  return `${a.accuracy.toFixed(1)} % (${a.detected}/${a.labelled}) · ${switches} · `
    + `${wrongModeText(a.wrong_mode_s, a.wrong_mode_pct)} in a wrong mode`;
}

/** Time in a wrong mode as text: "9.8 s (3.1 %)" (the share of the labelled time, when known). */
export function wrongModeText(seconds, pct) {
  const share = pct === null || pct === undefined ? "" : ` (${Number(pct).toFixed(1)} %)`;
  return `${secondsText(seconds)}${share}`;
}

/** What that accuracy was measured with and on: "approved v2 over 5 labelled trials". */
export function accuracyBasis(a) {
  return `${a.set === "approved" ? `approved v${a.version}` : "Table I defaults"} over `
    + `${a.trials} labelled trial${a.trials === 1 ? "" : "s"}`;
}
