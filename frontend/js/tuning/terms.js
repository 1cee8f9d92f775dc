// The tuning vocabulary, as every page names and shows it: the three methods, the threshold
// pairs (and "all" of them), a threshold's unit and value, an accuracy, and the badges of a
// threshold set's and a tuning job's status. Used by the subject and job pages and js/tuning/.

import { badge } from "../dom.js";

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
