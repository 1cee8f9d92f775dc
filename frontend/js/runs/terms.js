// The personalization run's vocabulary (docs/frontend.md, "Personalization during the
// session"): how a run's status, its end, a step's changed thresholds and the evaluations
// spent per pair read, and the one place that fetches a run, its list and its scoreboard.
// Used by js/live/run.js, js/runs/*.js and views/run.js.

import * as api from "../api.js";
import { PAIRS, badge, h } from "../dom.js";
import { jobBadge, methodShort, num, unitOf } from "../tuning/terms.js";

/** Why a run ended, in words. */
export const END_REASONS = {
  approved: "its candidate was approved",
  stopped: "a clinician stopped it",
  budget: "its budget is spent",
  session_ended: "the session ended",
};

/** The run's defaults, as the contract gives them (the server applies the same). */
export const RUN_DEFAULTS = { method: "bo", budget_per_pair: 30, step_iterations: 10, quiet_s: 20 };

/** A badge for the run's status: active, or ended with its reason. */
export function runBadge(run) {
  if (run.status === "active") return badge("active", "ok");
  return badge(run.end_reason ? `ended: ${run.end_reason.replace("_", " ")}` : "ended", "neutral");
}

/** "BO" for the method (the short name of the tuning pages). */
export { methodShort }; // the tuning vocabulary's (tuning/terms.js)

/** The pairs of a run as the page names them ("all three pairs" when they are). */
export function pairsText(pairs) {
  const list = pairs || [];
  return PAIRS.every((p) => list.includes(p)) ? "all three pairs" : list.join(", ");
}

/** "W-S/S-W 12 of 30 · W-SA/SA-W 10 of 30" (evaluations spent per pair of the budget). */
export function evaluationsText(run) {
  return (run.pairs || []).map((p) => `${p} ${(run.evaluations || {})[p] ?? 0} of ${run.budget_per_pair}`)
    .join(" · ");
}

/** A step's changed thresholds: one line per transition, "W-SA 20.00 → 22.50 deg". */
export function changedList(changed, hookName) {
  const entries = Object.entries(changed || {});
  if (!entries.length) return h("span", { class: "muted", hook: hookName }, "no threshold changed");
  return h("ul", { class: "run-changed", hook: hookName }, entries.map(([t, [before, after]]) =>
    h("li", { dataset: { transition: t } }, h("strong", {}, t), ` ${num(before)} → ${num(after)} ${unitOf(t)}`)));
}

/** The step's job status as a badge linking to the job page (— while no job exists yet). */
export function stepJob(step) {
  if (!step.job_id) return h("span", { class: "muted" }, "—");
  return h("a", { href: `#/jobs/${step.job_id}`, hook: "run-step-job" }, jobBadge(step.job_status),
    ` job ${step.job_id}`);
}

/** Trial ids as the page names them ("trials 1, 2"), with `numberOf(id)` from the session. */
export function trialsText(ids, numberOf) {
  if (!ids || !ids.length) return "—";
  return `${ids.length === 1 ? "trial" : "trials"} ${ids.map(numberOf).join(", ")}`;
}

export const getRun = (runId, opts) => api.get(`/personalization-runs/${runId}`, {}, opts);
export const listRuns = (sessionId, opts) => api.get(`/sessions/${sessionId}/personalization-runs`, {}, opts);
export const getScoreboard = (runId, opts) => api.get(`/personalization-runs/${runId}/scoreboard`, {}, opts);
