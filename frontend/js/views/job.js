// Tuning job: live progress (server-sent events), convergence, BO surrogate vs grid, accuracy
// before/after, ICF with old vs new thresholds, and the decision on the proposed threshold set
// (approve = electronic signature with the password and its meaning; reject with a reason).
// This module loads the job and lays the page out; js/tuning/progress.js shows its progress,
// js/tuning/results.js draws what it found and js/tuning/approval.js the decision.

import * as api from "../api.js";
import { purge } from "../charts/plot.js";
import { banner, h, replace } from "../dom.js";
import { people } from "../people.js";
import { decisionPanel } from "../tuning/approval.js";
import { progressPanel } from "../tuning/progress.js";
import { resultPanels, summaryPanel } from "../tuning/results.js";
import { METHODS, jobBadge, pairLabel } from "../tuning/terms.js";

/** The thresholds a job's set replaces ({id, values, caption}), or null when unknown. */
async function baselineFor(job, sets, proposed, opts) {
  const approved = sets.find((s) => s.status === "approved" && (!proposed || s.id !== proposed.id));
  if (approved) {
    return { id: approved.id, values: approved.thresholds.thresholds,
      caption: `Approved v${approved.version}` };
  }
  if (proposed && proposed.status !== "proposed") {
    const earlier = sets.filter((s) => s.status === "superseded" && s.version < proposed.version)
      .sort((a, b) => b.version - a.version)[0];
    if (earlier) {
      return { id: earlier.id, values: earlier.thresholds.thresholds,
        caption: `Approved before (v${earlier.version})` };
    }
    return null;
  }
  // Nothing approved: the device runs the Table I defaults; an evaluation reports them.
  const trialId = Object.keys(job.label_revisions || {})[0];
  if (!trialId) return null;
  try {
    const evaluation = await api.get(`/trials/${trialId}/evaluation`, {}, opts);
    if (evaluation.threshold_set && evaluation.threshold_set.source === "table_i") {
      return { id: null, values: evaluation.threshold_set.thresholds, caption: "Table I defaults" };
    }
  } catch (err) {
    if (err.name === "AbortError") throw err;
  }
  return null;
}

/** The job, its subject, its versions (with their ETag), the subject's trials and who is who. */
async function fetchJob(jobId, ctx, opts) {
  const job = await api.get(`/tuning-jobs/${jobId}`, {}, opts);
  const [subject, setsFull, trials, who] = await Promise.all([
    api.get(`/subjects/${job.subject_id}`, {}, opts),
    api.requestFull("GET", `/subjects/${job.subject_id}/threshold-sets`, opts),
    api.get(`/subjects/${job.subject_id}/trials`, {}, opts).catch((err) => {
      if (err.name === "AbortError") throw err;
      return [];
    }),
    people(ctx),
  ]);
  return { job, subject, sets: setsFull.data || [], etag: setsFull.headers.get("etag"), trials, who };
}

/** A trial id → the subject's name of it ("trial 3" when unknown). */
function trialNamer(trials) {
  const byId = new Map(trials.map((t) => [t.id, t]));
  return (id) => (byId.get(id) ? byId.get(id).name || `trial ${byId.get(id).number}`
    : `trial ${id}`);
}

function jobHeader(job, subject) {
  const method = METHODS[job.method];
  return h("header", { class: "panel job-header", hook: "job-header" },
    h("p", { class: "muted small crumbs" }, h("a", { href: "#/subjects" }, "Subjects"), " / ",
      h("a", { href: `#/subjects/${subject.id}`, hook: "job-subject-link" }, subject.code), " / "),
    h("h1", {}, `Tuning job ${job.id}: ${method ? method.short : job.method} ${pairLabel(job.pair)}`,
      " ", h("span", { hook: "job-status-badge" }, jobBadge(job.status))),
    h("p", { class: "muted small" }, method ? method.explain : ""));
}

/** What the job ended with: the failure, the cancellation, or its result and the decision. */
function outcomePanels(page, { job, subject, etag, proposed, baseline, trialName }) {
  if (job.status === "failed") {
    return [h("section", { class: "panel failed", hook: "job-error", role: "alert" },
      h("h2", {}, "The job failed"), h("p", {}, job.error || "No reason was recorded."),
      h("p", { class: "muted small" }, "Fix the cause (for example label the trials) and start a "
        + "new job from the subject page."))];
  }
  if (job.status === "cancelled") {
    return [h("section", { class: "panel", hook: "job-cancelled" },
      h("p", {}, "The job was cancelled; it proposes no threshold set."))];
  }
  if (job.status === "succeeded" && job.result) {
    return [summaryPanel(job, trialName),
      decisionPanel(page, { job, subject, etag, proposed, baseline }),
      ...resultPanels(page, { job, subject, proposed, baseline })];
  }
  return [];
}

export async function render(main, ctx) {
  const jobId = Number(ctx.params[0]);
  const opts = { signal: ctx.signal };
  const plots = [];
  const live = { source: null, timer: null, inFlight: false, lastPlotMs: 0, again: false };
  let baseline = null; // the thresholds this job's set replaces, kept across reloads of the view
  const stopLive = () => {
    if (live.source) live.source.close();
    live.source = null;
    clearTimeout(live.timer);
  };
  // What the panels of js/tuning/ share: who is who, the live progress, how to load the job again.
  const page = { ctx, main, opts, plots, live, stopLive, who: (id) => `user #${id}`,
    reload: () => load().catch(showLoadError) };

  function showLoadError(err) {
    if (err && err.name === "AbortError") return;
    banner(`The job could not be reloaded: ${err.message}`, "error");
  }

  async function load() {
    stopLive();
    const { job, subject, sets, etag, trials, who } = await fetchJob(jobId, ctx, opts);
    page.who = who;
    const trialName = trialNamer(trials);
    const proposed = sets.find((s) => s.tuning_job_id === job.id) || null;
    if (job.status === "succeeded") baseline = baseline || await baselineFor(job, sets, proposed, opts);

    plots.splice(0).forEach(purge);
    const parts = [jobHeader(job, subject), progressPanel(page, job, trialName),
      ...outcomePanels(page, { job, subject, etag, proposed, baseline, trialName })];
    replace(main, h("div", { class: "tuning job-page", hook: "job-page",
      dataset: { jobStatus: job.status } }, parts));
    document.title = `Job ${job.id} · ${subject.code} · exotune`;
  }

  await load();
  return () => {
    stopLive();
    plots.forEach(purge);
  };
}
