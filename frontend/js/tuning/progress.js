// A tuning job's progress while it runs and after: the progress bar and its sentence, the
// convergence plot (redrawn at most twice a second), the cancel button, the job's server-sent
// events, and the facts of the job (method, pair, trials, seed, who and when). Used by views/job.js.

import * as api from "../api.js";
import { plotInto } from "../charts/plot.js";
import { busy, h, replace, when } from "../dom.js";
import { facts } from "./results.js";
import { ALL_PAIRS, METHODS, jobBadge } from "./terms.js";

export const FINISHED = ["succeeded", "failed", "cancelled"];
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

/** "12 of 30 evaluations · best J 0.4500" (a job of all pairs names the pair being tuned). */
function countText(p) {
  const bestJ = p.best_j !== undefined && p.best_j !== null
    ? ` · best J ${Number(p.best_j).toPrecision(4)}` : "";
  // A job of all three pairs: the count runs across them; say which pair is being tuned.
  return p.pair
    ? `${p.iteration || 0} of ${p.total} evaluations · now ${p.pair} `
      + `(${p.pair_iteration ?? "?"} of ${p.pair_total ?? "?"})${bestJ ? `${bestJ} of this pair` : ""}`
    : `${p.iteration || 0} of ${p.total} evaluations${bestJ}`;
}

/** Set the bar and its sentence for a job's status and progress. */
function showProgress(bar, text, job, status, progress) {
  const p = progress || {};
  if (p.total) {
    bar.max = p.total;
    bar.value = p.iteration || 0;
    text.textContent = countText(p);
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
}

/** The bar, its sentence and the status badge; update(status, progress) redraws them. */
function progressReadout(page, job) {
  const bar = h("progress", { hook: "job-progress", class: "job-progress",
    "aria-labelledby": "job-progress-label" });
  const text = h("span", { hook: "job-progress-text", class: "num" });
  const statusEl = h("span", { hook: "job-status" }, jobBadge(job.status));
  const update = (status, progress) => {
    replace(statusEl, jobBadge(status));
    const headerBadge = page.main.querySelector('[data-hook="job-status-badge"]');
    if (headerBadge) replace(headerBadge, jobBadge(status));
    showProgress(bar, text, job, status, progress);
  };
  update(job.status, job.progress);
  return { bar, text, statusEl, update };
}

/** The convergence plot and refresh(), which redraws it at most every PLOT_EVERY_MS. */
function convergencePlot(page, job) {
  const { ctx, plots, live } = page;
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
  const refresh = () => {
    if (job.method === "sba") return;
    const wait = live.lastPlotMs + PLOT_EVERY_MS - Date.now();
    if (live.inFlight || wait > 0) {
      live.again = true;
      if (!live.inFlight && !live.timer) {
        live.timer = setTimeout(() => { live.timer = null; refresh(); }, Math.max(wait, 0));
      }
      return;
    }
    live.inFlight = true;
    live.again = false;
    live.lastPlotMs = Date.now();
    plotInto(conv, `/plots/tuning-jobs/${job.id}/convergence`, {}, ctx.signal).finally(() => {
      live.inFlight = false;
      if (live.again && !ctx.signal.aborted) refresh();
    });
  };
  return { conv, refresh };
}

/** "Cancel job" for a clinician while the job has not finished (else null). */
function cancelButton(page, job, note) {
  if (FINISHED.includes(job.status) || !page.ctx.hasRole("clinician")) return null;
  const cancel = h("button", { type: "button", class: "danger", hook: "job-cancel" }, "Cancel job");
  cancel.addEventListener("click", async () => {
    try {
      await busy(cancel, "Cancelling…", () => api.post(`/tuning-jobs/${job.id}/cancel`, undefined, page.opts));
      note.textContent = "Cancel requested: the job stops after its current evaluation.";
    } catch (err) {
      if (err.name !== "AbortError") note.textContent = `Could not cancel: ${err.message}`;
    }
  });
  return cancel;
}

/** Follow a running job's events: progress redraws, done reloads the page. */
function followEvents(page, job, { note, update, refreshPlot }) {
  const { live } = page;
  if (FINISHED.includes(job.status)) return;
  live.source = api.events(`/tuning-jobs/${job.id}/events`, {
    progress: (data) => {
      note.textContent = "";
      update(data.status, data.progress);
      refreshPlot();
    },
    done: () => {
      page.stopLive();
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

/** What the job is: status, method, pair, trials, seed, who created it and when it ran. */
function jobFacts(page, job, trialName, statusEl) {
  const method = METHODS[job.method];
  return facts([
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
  ]);
}

/**
 * The "Progress" panel (and, but for SBA, the "Convergence" one beside it). `page` is
 * {ctx, main, opts, plots, who, reload, live, stopLive}; `live` holds the event source and the
 * plot's refresh timer, which stopLive() ends.
 */
export function progressPanel(page, job, trialName) {
  const readout = progressReadout(page, job);
  const note = h("p", { class: "muted small", hook: "job-live-note", role: "status" });
  const { conv, refresh } = convergencePlot(page, job);
  const cancel = cancelButton(page, job, note);
  followEvents(page, job, { note, update: readout.update, refreshPlot: refresh });
  const progress = h("section", { class: "panel", "aria-labelledby": "job-progress-title" },
    h("h2", { id: "job-progress-title" }, "Progress"),
    h("div", { class: "progress-row" },
      h("span", { id: "job-progress-label", class: "visually-hidden" }, "Evaluations done"),
      readout.bar, readout.text),
    note,
    cancel ? h("div", { class: "row" }, cancel) : null,
    jobFacts(page, job, trialName, readout.statusEl));
  if (job.method === "sba") return progress; // one step: no convergence to show
  return h("div", { class: "grid-2" }, progress,
    h("section", { class: "panel", "aria-labelledby": "job-conv-title" },
      h("h2", { id: "job-conv-title" }, "Convergence"), conv));
}
