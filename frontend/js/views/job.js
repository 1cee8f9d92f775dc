// Tuning job: live progress (server-sent events), convergence, BO surrogate vs grid, accuracy
// before/after, ICF with old vs new thresholds, and the decision on the proposed threshold set
// (approve = electronic signature with the password and its meaning; reject with a reason).
// This module loads the job and shows its progress; js/tuning/results.js draws what it found
// and js/tuning/approval.js the decision.

import * as api from "../api.js";
import { purge } from "../charts/plot.js";
import { banner, busy, h, replace, when } from "../dom.js";
import { decisionPanel } from "../tuning/approval.js";
import { facts, resultPanels, summaryPanel } from "../tuning/results.js";
import { ALL_PAIRS, METHODS, jobBadge, pairLabel, people, plotInto } from "./subject.js";

const FINISHED = ["succeeded", "failed", "cancelled"];
const PLOT_EVERY_MS = 500; // the convergence plot is refreshed at most twice a second

function splitText(job, trialName) {
  const { train_trial_ids: train, eval_trial_ids: evaluate } = job.params || {};
  if (!(train && train.length) && !(evaluate && evaluate.length)) {
    return job.pair === ALL_PAIRS
      ? "default, per pair (its first two transitions train); the trials no pair trains on evaluate"
      : "default (first two transitions of the pair train, the rest evaluate)";
  }
  const names = (ids) => (ids && ids.length ? ids.map(trialName).join(", ") : "the rest");
  return `train: ${names(train)}; evaluate: ${names(evaluate)}`;
}

export async function render(main, ctx) {
  const jobId = Number(ctx.params[0]);
  const opts = { signal: ctx.signal };
  const plots = [];
  const live = { source: null, timer: null, inFlight: false, lastPlotMs: 0, again: false };
  let baseline = null; // the thresholds this job's set replaces, kept across reloads of the view
  // What the panels of js/tuning/ share: who is who, and how to load the job again.
  const page = { ctx, main, opts, plots, who: (id) => `user #${id}`,
    reload: () => load().catch(showLoadError) };

  const stopLive = () => {
    if (live.source) live.source.close();
    live.source = null;
    clearTimeout(live.timer);
  };

  async function baselineFor(job, sets, proposed) {
    if (baseline) return baseline;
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

  function progressPanel(job, trialName) {
    const method = METHODS[job.method];
    const bar = h("progress", { hook: "job-progress", class: "job-progress",
      "aria-labelledby": "job-progress-label" });
    const text = h("span", { hook: "job-progress-text", class: "num" });
    const statusEl = h("span", { hook: "job-status" }, jobBadge(job.status));
    const note = h("p", { class: "muted small", hook: "job-live-note", role: "status" });
    const update = (status, progress) => {
      replace(statusEl, jobBadge(status));
      const headerBadge = main.querySelector('[data-hook="job-status-badge"]');
      if (headerBadge) replace(headerBadge, jobBadge(status));
      const p = progress || {};
      if (p.total) {
        bar.max = p.total;
        bar.value = p.iteration || 0;
        const bestJ = p.best_j !== undefined && p.best_j !== null
          ? ` · best J ${Number(p.best_j).toPrecision(4)}` : "";
        // A job of all three pairs: the count runs across them; say which pair is being tuned.
        text.textContent = p.pair
          ? `${p.iteration || 0} of ${p.total} evaluations · now ${p.pair} `
            + `(${p.pair_iteration ?? "?"} of ${p.pair_total ?? "?"})${bestJ ? `${bestJ} of this pair` : ""}`
          : `${p.iteration || 0} of ${p.total} evaluations${bestJ}`;
      } else if (status === "queued") {
        bar.removeAttribute("value");
        text.textContent = "waiting for the job queue to start it…";
      } else if (job.method === "sba") {
        bar.max = 1;
        bar.value = FINISHED.includes(status) ? 1 : 0;
        text.textContent = "SBA computes the thresholds in one step (no iterations).";
      } else if (FINISHED.includes(status)) {
        bar.max = 1;
        bar.value = 0;
        text.textContent = "no evaluations recorded";
      } else {
        bar.removeAttribute("value");
        text.textContent = "starting…";
      }
      bar.dataset.updates = String(Number(bar.dataset.updates || 0) + 1);
    };
    update(job.status, job.progress);

    const conv = h("div", { class: "plot", hook: "job-convergence-plot", role: "img",
      "aria-label": "Objective J per evaluation and the best so far" });
    plots.push(conv);
    if (job.method === "sba") {
      conv.classList.add("plot-message");
      replace(conv, h("p", { class: "muted" }, "SBA evaluates no objective, so there is no convergence "
        + "to plot: it scales the population thresholds by this subject's ICF statistics."));
    } else {
      plotInto(conv, `/plots/tuning-jobs/${job.id}/convergence`, {}, ctx.signal);
    }
    const refreshPlot = () => {
      if (job.method === "sba") return;
      const wait = live.lastPlotMs + PLOT_EVERY_MS - Date.now();
      if (live.inFlight || wait > 0) {
        live.again = true;
        if (!live.inFlight && !live.timer) {
          live.timer = setTimeout(() => { live.timer = null; refreshPlot(); }, Math.max(wait, 0));
        }
        return;
      }
      live.inFlight = true;
      live.again = false;
      live.lastPlotMs = Date.now();
      plotInto(conv, `/plots/tuning-jobs/${job.id}/convergence`, {}, ctx.signal).finally(() => {
        live.inFlight = false;
        if (live.again && !ctx.signal.aborted) refreshPlot();
      });
    };

    let cancel = null;
    if (!FINISHED.includes(job.status) && ctx.hasRole("clinician")) {
      cancel = h("button", { type: "button", class: "danger", hook: "job-cancel" }, "Cancel job");
      cancel.addEventListener("click", async () => {
        try {
          await busy(cancel, "Cancelling…", () => api.post(`/tuning-jobs/${job.id}/cancel`, undefined, opts));
          note.textContent = "Cancel requested: the job stops after its current evaluation.";
        } catch (err) {
          if (err.name !== "AbortError") note.textContent = `Could not cancel: ${err.message}`;
        }
      });
    }

    if (!FINISHED.includes(job.status)) {
      live.source = api.events(`/tuning-jobs/${job.id}/events`, {
        progress: (data) => {
          note.textContent = "";
          update(data.status, data.progress);
          refreshPlot();
        },
        done: () => {
          stopLive();
          page.reload();
        },
      }, {
        onError: () => {
          if (!live.source) return;
          note.textContent = live.source.readyState === EventSource.CLOSED
            ? "Live progress stopped (the connection was refused). Reload the page to see the latest state."
            : "The connection to the server dropped; reconnecting…";
        },
      });
    }

    const timing = [
      ["Status", statusEl],
      ["Method", method ? method.label : job.method],
      ["Pair", job.pair === ALL_PAIRS
        ? "All three, one after another (W-S/S-W → W-SA/SA-W → W-SD/SD-W), each from the "
          + "previous pair's result" : job.pair],
      ["Trials", splitText(job, trialName)],
      job.method === "bo" ? ["BO iterations", String(job.params.iterations ?? 30)] : null,
      ["Seed", String(job.params.seed ?? 0)],
      ["Created", when(job.created_at)],
      ["Created by", h("span", { hook: "job-created-by" },
        job.created_by_email || page.who(job.created_by))],
      ["Started", when(job.started_at)],
      ["Finished", when(job.finished_at)],
    ];
    const progress = h("section", { class: "panel", "aria-labelledby": "job-progress-title" },
      h("h2", { id: "job-progress-title" }, "Progress"),
      h("div", { class: "progress-row" },
        h("span", { id: "job-progress-label", class: "visually-hidden" }, "Evaluations done"),
        bar, text),
      note,
      cancel ? h("div", { class: "row" }, cancel) : null,
      facts(timing));
    if (job.method === "sba") return progress; // one step: no convergence to show
    return h("div", { class: "grid-2" }, progress,
      h("section", { class: "panel", "aria-labelledby": "job-conv-title" },
        h("h2", { id: "job-conv-title" }, "Convergence"), conv));
  }

  function showLoadError(err) {
    if (err && err.name === "AbortError") return;
    banner(`The job could not be reloaded: ${err.message}`, "error");
  }

  async function load() {
    stopLive();
    const job = await api.get(`/tuning-jobs/${jobId}`, {}, opts);
    const [subject, setsFull, trials, whoFn] = await Promise.all([
      api.get(`/subjects/${job.subject_id}`, {}, opts),
      api.requestFull("GET", `/subjects/${job.subject_id}/threshold-sets`, opts),
      api.get(`/subjects/${job.subject_id}/trials`, {}, opts).catch((err) => {
        if (err.name === "AbortError") throw err;
        return [];
      }),
      people(ctx),
    ]);
    page.who = whoFn;
    const sets = setsFull.data || [];
    const etag = setsFull.headers.get("etag");
    const byId = new Map(trials.map((t) => [t.id, t]));
    const trialName = (id) => (byId.get(id) ? byId.get(id).name || `trial ${byId.get(id).number}`
      : `trial ${id}`);
    const proposed = sets.find((s) => s.tuning_job_id === job.id) || null;
    if (job.status === "succeeded") baseline = await baselineFor(job, sets, proposed);

    plots.splice(0).forEach(purge);
    const method = METHODS[job.method];
    const parts = [
      h("header", { class: "panel job-header", hook: "job-header" },
        h("p", { class: "muted small crumbs" }, h("a", { href: "#/subjects" }, "Subjects"), " / ",
          h("a", { href: `#/subjects/${subject.id}`, hook: "job-subject-link" }, subject.code), " / "),
        h("h1", {}, `Tuning job ${job.id}: ${method ? method.short : job.method} ${pairLabel(job.pair)}`,
          " ", h("span", { hook: "job-status-badge" }, jobBadge(job.status))),
        h("p", { class: "muted small" }, method ? method.explain : "")),
      progressPanel(job, trialName),
    ];
    if (job.status === "failed") {
      parts.push(h("section", { class: "panel failed", hook: "job-error", role: "alert" },
        h("h2", {}, "The job failed"), h("p", {}, job.error || "No reason was recorded."),
        h("p", { class: "muted small" }, "Fix the cause (for example label the trials) and start a "
          + "new job from the subject page.")));
    } else if (job.status === "cancelled") {
      parts.push(h("section", { class: "panel", hook: "job-cancelled" },
        h("p", {}, "The job was cancelled; it proposes no threshold set.")));
    } else if (job.status === "succeeded" && job.result) {
      parts.push(summaryPanel(job, trialName));
      parts.push(decisionPanel(page, { job, subject, etag, proposed, baseline }));
      parts.push(...resultPanels(page, { job, subject, proposed, baseline }));
    }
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
