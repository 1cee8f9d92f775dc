// Tuning job: live progress (server-sent events), convergence, BO surrogate vs grid, accuracy
// before/after, ICF with old vs new thresholds, and the decision on the proposed threshold set
// (approve = electronic signature with the password and its meaning; reject with a reason).

import * as api from "../api.js";
import { purge } from "../charts/plot.js";
import { TRANSITIONS, badge, banner, busy, field, h, replace, table, when } from "../dom.js";
import { METHODS, jobBadge, num, people, percent, plotInto, setBadge, unitOf } from "./subject.js";

const FINISHED = ["succeeded", "failed", "cancelled"];
const PLOT_EVERY_MS = 500; // the convergence plot is refreshed at most twice a second
const CHANGED = 1e-9;

function facts(pairs) {
  return h("dl", { class: "facts" }, pairs.filter(Boolean).map(([k, v]) =>
    h("div", {}, h("dt", {}, k), h("dd", {}, v))));
}

function splitText(job, trialName) {
  const { train_trial_ids: train, eval_trial_ids: evaluate } = job.params || {};
  if (!(train && train.length) && !(evaluate && evaluate.length)) {
    return "default (first two transitions of the pair train, the rest evaluate)";
  }
  const names = (ids) => (ids && ids.length ? ids.map(trialName).join(", ") : "the rest");
  return `train: ${names(train)}; evaluate: ${names(evaluate)}`;
}

function delta(oldValue, newValue, unit) {
  if (oldValue === null || oldValue === undefined) return { changed: null, text: "—" };
  const d = Number(newValue) - Number(oldValue);
  if (Math.abs(d) <= CHANGED) return { changed: false, text: "unchanged" };
  const arrow = d > 0 ? "↑" : "↓";
  const sign = d > 0 ? "+" : "−";
  return { changed: true, text: `changed ${arrow} ${sign}${Math.abs(d).toFixed(2)} ${unit}` };
}

/** Old → new per transition; a changed row says so in words and with an arrow, not only colour. */
function diffTable(oldValues, newValues, oldCaption, newCaption) {
  const rows = TRANSITIONS.map((t) => ({ transition: t, old: oldValues ? oldValues[t] : null,
    new: newValues[t], ...delta(oldValues ? oldValues[t] : null, newValues[t], unitOf(t)) }));
  const el = table([
    { label: "Transition", value: (r) => h("strong", {}, r.transition) },
    { label: oldCaption, value: (r) => num(r.old), num: true },
    { label: "", value: () => h("span", { "aria-hidden": "true", class: "muted" }, "→") },
    { label: newCaption, value: (r) => num(r.new), num: true },
    { label: "Unit", value: (r) => unitOf(r.transition) },
    { label: "Change", value: (r) => (r.changed ? h("strong", { class: "change" }, r.text)
      : h("span", { class: "muted" }, r.text)) },
  ], rows, { hookName: "job-diff", rowHook: (r) => ({ transition: r.transition,
    changed: r.changed === null ? "unknown" : String(r.changed) }) });
  el.classList.add("diff");
  el.querySelectorAll('tbody tr[data-changed="true"]').forEach((tr) => tr.classList.add("changed"));
  return { el, rows };
}

function accuracyTable(result) {
  const before = (result.before && result.before.transitions) || {};
  const after = (result.after && result.after.transitions) || {};
  const cell = (c) => (c && c.total ? `${percent(c.accuracy)} (${c.correct}/${c.total})`
    : h("span", { class: "muted" }, "no transitions"));
  const change = (b, a) => {
    if (!(b && b.total && a && a.total)) return h("span", { class: "muted" }, "—");
    const d = a.accuracy - b.accuracy;
    if (Math.abs(d) < 0.05) return h("span", { class: "muted" }, "same");
    return h("strong", { class: d > 0 ? "better" : "worse" },
      `${d > 0 ? "better ↑ +" : "worse ↓ −"}${Math.abs(d).toFixed(1)} points`);
  };
  const rows = [...TRANSITIONS.map((t) => ({ name: t, b: before[t], a: after[t] })),
    { name: "Overall", b: result.before && result.before.overall, a: result.after && result.after.overall }];
  return table([
    { label: "Transition", value: (r) => h("strong", {}, r.name) },
    { label: "Before (current)", value: (r) => cell(r.b), num: true },
    { label: "After (tuned)", value: (r) => cell(r.a), num: true },
    { label: "Change", value: (r) => change(r.b, r.a) },
  ], rows, { hookName: "job-accuracy-table", rowHook: (r) => ({ transition: r.name }),
    caption: "Detected transitions on the evaluation trials, before and after tuning" });
}

export async function render(main, ctx) {
  const jobId = Number(ctx.params[0]);
  const opts = { signal: ctx.signal };
  const plots = [];
  const live = { source: null, timer: null, inFlight: false, lastPlotMs: 0, again: false };
  let baseline = null; // the thresholds this job's set replaces, kept across reloads of the view
  let who = (id) => `user #${id}`;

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
        text.textContent = `${p.iteration || 0} of ${p.total} evaluations`
          + (p.best_j !== undefined && p.best_j !== null ? ` · best J ${Number(p.best_j).toPrecision(4)}` : "");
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
          load().catch(showLoadError);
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
      ["Pair", job.pair],
      ["Trials", splitText(job, trialName)],
      job.method === "bo" ? ["BO iterations", String(job.params.iterations ?? 30)] : null,
      ["Seed", String(job.params.seed ?? 0)],
      ["Created", when(job.created_at)],
      ["Created by", who(job.created_by)],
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

  function summaryPanel(job, trialName) {
    const r = job.result;
    // The core names a server trial "trial <id>": show the subject's own trial names.
    const evalNames = ((r.before && r.before.trials) || []).map((t) => {
      const found = /^trial (\d+)$/.exec(t.name || "");
      return found ? trialName(Number(found[1])) : t.name;
    }).filter(Boolean);
    return h("section", { class: "panel", hook: "job-summary", "aria-labelledby": "job-summary-title" },
      h("h2", { id: "job-summary-title" }, "Result"),
      facts([
        ["Objective evaluations", String(r.evaluations)],
        ["Search time", `${Number(r.seconds).toFixed(1)} s`],
        ["J of the proposed thresholds", r.best_j === null ? "—" : Number(r.best_j).toPrecision(4)],
        ["Overall accuracy", `${percent(r.before && r.before.overall && r.before.overall.accuracy)} → `
          + `${percent(r.after && r.after.overall && r.after.overall.accuracy)}`],
        ["Evaluation trials", evalNames.length ? evalNames.join(", ") : "none"],
      ]),
      r.notes && r.notes.length ? h("ul", { class: "notes" }, r.notes.map((n) => h("li", {}, n))) : null,
      job.stale ? h("p", { class: "banner info", hook: "job-stale" }, "Labels of the trials this job "
        + "used have changed since it ran: its result may not match the current labels.") : null,
    );
  }

  function decisionPanel(job, subject, etag, proposed) {
    const title = h("h2", { id: "job-set-title" }, "Proposed threshold set");
    const section = h("section", { class: "panel decision", hook: "job-set",
      "aria-labelledby": "job-set-title" }, title);
    if (!proposed) {
      section.append(h("p", { class: "muted", hook: "job-set-none" }, job.status === "succeeded"
        ? "This job's threshold set was not found among the subject's versions."
        : "Only a job that succeeded proposes a threshold set."));
      return section;
    }
    section.dataset.setId = String(proposed.id);
    section.dataset.status = proposed.status;
    const newValues = proposed.thresholds.thresholds;
    const diff = diffTable(baseline && baseline.values, newValues,
      baseline ? baseline.caption : "Before", `Proposed v${proposed.version}`);
    const changedRows = diff.rows.filter((r) => r.changed);
    section.append(h("p", {}, `Version ${proposed.version} of ${subject.code} `,
      h("span", { hook: "job-set-status" }, setBadge(proposed.status)),
      ` · ${changedRows.length} of 6 thresholds changed`));
    if (!baseline) {
      section.append(h("p", { class: "muted small" }, "Before this set the device ran the Table I "
        + "defaults; their values are not shown here."));
    }
    section.append(diff.el);

    if (proposed.status !== "proposed") {
      const verb = proposed.status === "rejected" ? "Rejected" : "Approved";
      section.append(h("p", { class: `decision-note ${proposed.status}`, hook: "job-decision" },
        h("strong", {}, `${verb} by ${who(proposed.decided_by)}`), ` on ${when(proposed.decided_at)}`,
        proposed.meaning ? [proposed.status === "rejected" ? " — reason: " : " — meaning: ",
          h("q", {}, proposed.meaning)] : "",
        proposed.status === "superseded" ? " (a newer version has been approved since)" : ""));
      return section;
    }
    if (!ctx.hasRole("clinician")) {
      section.append(h("p", { class: "muted", hook: "job-observer-note" }, "Approving or rejecting "
        + `a threshold set is for clinicians; you are logged in as ${ctx.user.role}.`));
      return section;
    }
    const approve = h("button", { type: "button", class: "primary", hook: "job-approve" },
      "Approve…");
    const reject = h("button", { type: "button", hook: "job-reject" }, "Reject…");
    approve.addEventListener("click", () => approveDialog(proposed, subject, etag, changedRows, approve));
    reject.addEventListener("click", () => rejectDialog(proposed, subject, reject));
    section.append(h("div", { class: "row decision-actions" }, approve, reject,
      h("span", { class: "muted small" }, "Approval is signed with your password; the device uses "
        + "the approved set from its next step on.")));
    return section;
  }

  function openDialog(dialog, opener, first) {
    main.append(dialog);
    dialog.addEventListener("close", () => { dialog.remove(); opener.focus(); });
    dialog.showModal();
    first.focus();
  }

  function approveDialog(set, subject, etag, changedRows, opener) {
    const password = h("input", { type: "password", required: true, autocomplete: "current-password",
      hook: "approve-password", name: "password" });
    const meaning = h("input", { type: "text", required: true, maxlength: 255, value: "approved for use",
      hook: "approve-meaning", name: "meaning" });
    const error = h("p", { class: "field-error", role: "alert", hook: "approve-error" });
    const submit = h("button", { type: "submit", class: "primary", hook: "approve-submit" },
      "Sign and approve");
    const cancel = h("button", { type: "button", hook: "approve-cancel" }, "Cancel");
    const form = h("form", { novalidate: true },
      h("h2", { id: "approve-title" }, `Approve v${set.version} for ${subject.code}`),
      h("p", {}, "Re-enter your password to sign. The signature, its meaning and the time are "
        + "recorded in the audit log; the previously approved set is superseded."),
      changedRows.length ? h("ul", { class: "change-list", hook: "approve-changes" },
        changedRows.map((r) => h("li", {}, h("strong", {}, r.transition), ` ${num(r.old)} → ${num(r.new)} `
          + `${unitOf(r.transition)} (${r.text})`))) : null,
      // Who signs (for password managers and screen readers; not editable).
      h("input", { type: "text", name: "username", autocomplete: "username", value: ctx.user.email,
        hidden: true, readonly: true }),
      field("Password", password),
      field("Meaning of the signature", meaning, "For example “approved for use”."),
      error,
      h("div", { class: "actions" }, cancel, submit));
    const dialog = h("dialog", { hook: "approve-dialog", "aria-labelledby": "approve-title",
      class: "approve-dialog" }, form);
    cancel.addEventListener("click", () => dialog.close());
    form.addEventListener("submit", async (event) => {
      event.preventDefault();
      error.textContent = "";
      if (!password.value) { error.textContent = "Enter your password to sign."; password.focus(); return; }
      if (!meaning.value.trim()) { error.textContent = "Say what the signature means."; meaning.focus(); return; }
      try {
        await busy(submit, "Approving…", () => api.request("POST", `/threshold-sets/${set.id}/approve`, {
          body: { password: password.value, meaning: meaning.value.trim() },
          headers: { "If-Match": etag || '"0"' }, signal: ctx.signal }));
      } catch (err) {
        if (err.name === "AbortError") return;
        error.textContent = err.message;
        if (err.status === 412 || err.status === 409) {
          // The versions changed meanwhile: decide again on what is current now.
          const reload = h("button", { type: "button", hook: "approve-reload" }, "Reload the versions");
          reload.addEventListener("click", () => { dialog.close(); load().catch(showLoadError); });
          error.append(" ", reload);
        }
        password.value = "";
        password.focus();
        return;
      }
      dialog.close();
      banner(`Threshold set v${set.version} of ${subject.code} is approved.`, "ok");
      await load().catch(showLoadError);
    });
    openDialog(dialog, opener, password);
  }

  function rejectDialog(set, subject, opener) {
    const reason = h("textarea", { required: true, maxlength: 255, rows: 3, hook: "reject-reason",
      name: "reason" });
    const error = h("p", { class: "field-error", role: "alert", hook: "reject-error" });
    const submit = h("button", { type: "submit", class: "danger", hook: "reject-submit" }, "Reject");
    const cancel = h("button", { type: "button", hook: "reject-cancel" }, "Cancel");
    const form = h("form", { novalidate: true },
      h("h2", { id: "reject-title" }, `Reject v${set.version} for ${subject.code}`),
      h("p", {}, "The set stays in the history as rejected, with your reason; the device keeps its "
        + "current thresholds."),
      field("Reason", reason, "For example “accuracy worse on stair descent”."),
      error,
      h("div", { class: "actions" }, cancel, submit));
    const dialog = h("dialog", { hook: "reject-dialog", "aria-labelledby": "reject-title" }, form);
    cancel.addEventListener("click", () => dialog.close());
    form.addEventListener("submit", async (event) => {
      event.preventDefault();
      error.textContent = "";
      if (!reason.value.trim()) { error.textContent = "Give the reason for rejecting."; reason.focus(); return; }
      try {
        await busy(submit, "Rejecting…", () => api.post(`/threshold-sets/${set.id}/reject`,
          { reason: reason.value.trim() }, opts));
      } catch (err) {
        if (err.name !== "AbortError") error.textContent = err.message;
        return;
      }
      dialog.close();
      banner(`Threshold set v${set.version} of ${subject.code} is rejected.`, "ok");
      await load().catch(showLoadError);
    });
    openDialog(dialog, opener, reason);
  }

  function resultPanels(job, subject, proposed) {
    const out = [];
    const surface = h("div", { class: "plot plot-wide", hook: "job-surrogate-plot", role: "img",
      "aria-label": "BO surrogate mean and acquisition beside the grid search's J" });
    plots.push(surface);
    if (job.method === "sba") {
      surface.classList.add("plot-message");
      replace(surface, h("p", { class: "muted" }, "SBA evaluates no objective, so there is no surface: "
        + "BO and GSA jobs show the BO surrogate beside the grid search's J here."));
    } else {
      plotInto(surface, `/plots/tuning-jobs/${job.id}/surrogate`, {}, ctx.signal,
        { top: 80, loading: "Computing the surrogate and the grid (a few seconds)…" });
    }
    out.push(h("section", { class: "panel", "aria-labelledby": "job-surface-title" },
      h("h2", { id: "job-surface-title" }, { sba: "Objective surface", gsa: "Objective J over the grid" }[
        job.method] || "BO surrogate and acquisition vs the grid search"),
      job.method === "sba" ? null : h("p", { class: "muted small" }, "J is the tuning error on the "
        + "training trials (lower is better). The grid shows J everywhere; BO models it from its "
        + "samples (numbered in order)."),
      surface));

    const acc = h("div", { class: "plot", hook: "job-accuracy-plot", role: "img",
      "aria-label": "Accuracy per transition before and after tuning" });
    plots.push(acc);
    plotInto(acc, `/plots/tuning-jobs/${job.id}/accuracy`, {}, ctx.signal);
    out.push(h("section", { class: "panel", "aria-labelledby": "job-acc-title" },
      h("h2", { id: "job-acc-title" }, "Accuracy before and after, per transition"),
      h("div", { class: "grid-2" }, accuracyTable(job.result), acc)));

    const icf = h("div", { class: "plot", hook: "job-icf-plot", role: "img",
      "aria-label": "ICF distributions with the old and the new thresholds" });
    plots.push(icf);
    const query = {};
    let icfNote = "Lines: the current thresholds and the proposed (“new”) ones.";
    if (proposed) {
      const decided = proposed.status === "approved" || proposed.status === "superseded";
      if (baseline && baseline.id) {
        query.threshold_set_id = baseline.id;
        query.compare_threshold_set_id = proposed.id;
        icfNote = `Lines: ${baseline.caption} and this job's set v${proposed.version} (“new”).`;
      } else if (!decided) {
        // Nothing approved: the server's default set is Table I, the thresholds in use.
        query.compare_threshold_set_id = proposed.id;
        icfNote = `Lines: the Table I defaults in use and this job's set v${proposed.version} (“new”).`;
      } else {
        query.threshold_set_id = proposed.id;
        icfNote = `Lines: this job's set v${proposed.version}, approved over the Table I defaults.`;
      }
    }
    plotInto(icf, `/plots/subjects/${subject.id}/icf`, query, ctx.signal, { top: 80 });
    out.push(h("section", { class: "panel", "aria-labelledby": "job-icf-title" },
      h("h2", { id: "job-icf-title" }, "Features at the transitions (ICF): old vs new thresholds"),
      h("p", { class: "muted small" }, icfNote), icf));
    return out;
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
    who = whoFn;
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
        h("h1", {}, `Tuning job ${job.id}: ${method ? method.short : job.method} ${job.pair}`,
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
      parts.push(decisionPanel(job, subject, etag, proposed));
      parts.push(...resultPanels(job, subject, proposed));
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
