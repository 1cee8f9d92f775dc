// Subject: who (code, exoskeleton), trials, the approved thresholds and their history, ICF plot,
// recent tuning jobs and the form that starts one (clinician and above).

import * as api from "../api.js";
import { drawFigure, purge } from "../charts/plot.js";
import { PAIRS, TRANSITIONS, badge, busy, empty, field, h, pct, replace, table, when } from "../dom.js";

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
const PAIR_HINTS = {
  one: "One pair per job; the other four thresholds stay as they are.",
  all: `Tunes ${PAIRS.join(", then ")}, each starting from the previous pair's result, and `
    + "proposes one set with all changes; BO iterations are per pair.",
};

/** How a job's pair reads in a sentence ("all" is the three, one after another). */
export function pairLabel(pair) {
  return pair === ALL_PAIRS ? "all three pairs" : pair;
}

const SET_KIND = { proposed: "warn", approved: "ok", superseded: "neutral", rejected: "bad" };
const JOB_KIND = { queued: "neutral", running: "neutral", succeeded: "ok", failed: "bad",
  cancelled: "neutral" };
const TRIAL_KIND = { recording: "warn", stopped: "neutral", imported: "neutral" };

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

/**
 * Who a user id is, where the API gave no email with it: an admin can list users, anyone knows
 * themself. Returns a function id → text.
 */
export async function people(ctx) {
  const names = new Map();
  if (ctx.user) names.set(ctx.user.id, ctx.user.email);
  if (ctx.hasRole("admin")) {
    try {
      for (const u of await api.get("/users", {}, { signal: ctx.signal })) names.set(u.id, u.email);
    } catch (err) {
      if (err.name === "AbortError") throw err;
    }
  }
  return (id) => (id === null || id === undefined ? "system" : names.get(id) || `user #${id}`);
}

/**
 * Draw the server's figure at path into el; on failure show the server's sentence instead.
 * `top` makes room between the figure's title and its subplot titles; y-axis labels get the
 * left margin they need (category names such as "steady walk (n=114)").
 */
export async function plotInto(el, path, query, signal, { top = null, loading = "Loading the figure…" } = {}) {
  if (el.dataset.drawn !== "true") {
    el.classList.add("plot-message");
    replace(el, h("p", { class: "muted", role: "status" }, loading));
  }
  try {
    const figure = await api.get(path, query, { signal });
    const layout = { ...(figure.layout || {}) };
    if (top !== null) layout.margin = { t: top, r: 20, b: 45, l: 60, ...(layout.margin || {}) };
    for (const key of Object.keys(layout)) {
      if (/^yaxis\d*$/.test(key)) layout[key] = { automargin: true, ...layout[key] };
    }
    if (el.dataset.drawn !== "true") replace(el);
    el.classList.remove("plot-message");
    delete el.dataset.error;
    // A fixed height: a responsive redraw (window resize) keeps the figure's own height.
    el.style.height = layout.height ? `${layout.height}px` : "";
    await drawFigure(el, { data: figure.data, layout });
  } catch (err) {
    if (err.name === "AbortError") return;
    purge(el);
    el.classList.add("plot-message");
    el.style.height = "";
    delete el.dataset.drawn;
    el.dataset.error = "true";
    replace(el, h("p", { class: "muted" }, err.message));
  }
}

/** A section's content, or the readable reason it could not be loaded. */
function failed(err, what) {
  return h("p", { class: "field-error", role: "alert", hook: "subject-section-error" },
    `${what} could not be loaded: ${err.message}`);
}

function thresholdRows(document) {
  const values = (document && document.thresholds) || {};
  return TRANSITIONS.map((t) => ({ transition: t, value: values[t] }));
}

export function thresholdsTable(document, hookName) {
  return table([
    { label: "Transition", value: (r) => h("strong", {}, r.transition) },
    { label: "Threshold", value: (r) => num(r.value), num: true },
    { label: "Unit", value: (r) => unitOf(r.transition) },
  ], thresholdRows(document), { hookName, rowHook: (r) => ({ transition: r.transition }) });
}

function header(subject, sets) {
  // The approved set's own metrics (percent), read from the list of versions.
  const approvedSet = sets.status === "fulfilled"
    ? sets.value.data.find((x) => x.status === "approved") : null;
  const accuracy = approvedSet && approvedSet.metrics
    ? percent(approvedSet.metrics.after_overall_accuracy) : pct(subject.approved_accuracy);
  const approved = subject.approved_version !== null && subject.approved_version !== undefined
    ? h("span", {}, `version ${subject.approved_version} `, badge("approved", "ok"))
    : h("span", { class: "muted" }, "none yet (Table I defaults)");
  const facts = [
    ["Exoskeleton", subject.exo_model],
    ["Height", subject.height_cm ? `${subject.height_cm} cm` : "—"],
    ["Weight", subject.weight_kg ? `${subject.weight_kg} kg` : "—"],
    ["Approved thresholds", approved],
    ["Approved set accuracy", accuracy],
    ["Awaiting approval", subject.proposed_count ? `${subject.proposed_count} set(s)`
      : "none"],
  ];
  return h("header", { class: "panel subject-header", hook: "subject-header" },
    h("div", { class: "row" },
      h("div", { class: "grow" },
        h("p", { class: "muted small crumbs" }, h("a", { href: "#/subjects" }, "Subjects"), " / "),
        h("h1", {}, "Subject ", h("span", { hook: "subject-code" }, subject.code)),
        subject.notes ? h("p", { class: "muted small" }, subject.notes) : null),
      h("a", { class: "button primary", href: `#/live?subject=${subject.id}`,
        hook: "subject-live-link" }, "Start live session"),
      // Plain same-origin links: the session cookie authenticates them (docs/report.md).
      h("a", { class: "button", href: `${api.API}/subjects/${subject.id}/report.pdf`, download: "",
        hook: "subject-report-pdf" }, "Report (PDF)"),
      h("a", { class: "button", href: `${api.API}/subjects/${subject.id}/report.html`,
        target: "_blank", rel: "noopener", hook: "subject-report-html" }, "Report (HTML)")),
    h("dl", { class: "facts" }, facts.map(([k, v]) => h("div", {}, h("dt", {}, k), h("dd", {}, v)))));
}

function trialsSection(result) {
  const body = [h("h2", { id: "trials-title" }, "Trials")];
  if (result.status === "rejected") return h("section", { class: "panel" }, body, failed(result.reason, "The trials"));
  const trials = result.value;
  if (!trials.length) {
    body.push(empty("No trials yet", "Start a live session to record trials, or import trial files "
      + "with the exotune command line (exotune import)."));
  } else {
    body.push(table([
      { label: "#", value: (t) => String(t.number), num: true },
      { label: "Trial", value: (t) => h("a", { href: `#/trials/${t.id}`, hook: "subject-trial-link" },
        t.name || `Trial ${t.number}`) },
      { label: "Status", value: (t) => badge(t.status, TRIAL_KIND[t.status] || "neutral") },
      { label: "Samples", value: (t) => (t.sample_count ?? 0).toLocaleString("en"), num: true },
      { label: "Labels", value: (t) => (t.label_count
        ? String(t.label_count) : h("span", { class: "muted" }, "none")), num: true },
      { label: "Started", value: (t) => when(t.started_at) },
    ], trials, { hookName: "subject-trials", rowHook: (t) => ({ trialId: t.id, hook: "subject-trial-row" }) }));
  }
  return h("section", { class: "panel", "aria-labelledby": "trials-title" }, body);
}

function approvedSection(sets) {
  const body = [h("h2", { id: "approved-title" }, "Approved thresholds")];
  if (sets.status === "rejected") return h("section", { class: "panel" }, body, failed(sets.reason, "The threshold sets"));
  const approved = sets.value.data.find((s) => s.status === "approved");
  if (!approved) {
    body.push(h("p", { class: "muted", hook: "subject-approved-none" },
      "No threshold set is approved for this subject yet: the device runs the population "
      + "(Table I) defaults, drawn dashed in the history below. Tune a pair, then approve the "
      + "proposed set on its job page."));
  } else {
    body.push(h("p", { class: "small muted" }, `Version ${approved.version}, ${approved.source_method}`,
      approved.decided_at ? `, approved ${when(approved.decided_at)}` : "",
      approved.meaning ? ` — “${approved.meaning}”` : ""));
    body.push(thresholdsTable(approved.thresholds, "subject-approved"));
  }
  return h("section", { class: "panel", "aria-labelledby": "approved-title" }, body);
}

function historySection(sets, who, ctx, plots) {
  const body = [h("h2", { id: "history-title" }, "Threshold set history")];
  const historyPlot = h("div", { class: "plot", hook: "subject-history-plot",
    role: "img", "aria-label": "Each threshold over the versions, marked by status" });
  if (sets.status === "rejected") {
    body.push(failed(sets.reason, "The threshold sets"));
  } else if (!sets.value.data.length) {
    body.push(empty("No threshold sets yet", "Run a tuning job below: its result is proposed as "
      + "version 1 and waits for a clinician's approval."));
  } else {
    const metric = (s, key) => (s.metrics && s.metrics[key] !== undefined ? percent(s.metrics[key]) : "—");
    body.push(table([
      { label: "Version", value: (s) => `v${s.version}`, num: true },
      { label: "Status", value: (s) => setBadge(s.status) },
      { label: "Method", value: (s) => (METHODS[s.source_method] ? METHODS[s.source_method].short
        : s.source_method) },
      { label: "Proposed by", value: (s) => (s.tuning_job_id
        ? h("a", { href: `#/jobs/${s.tuning_job_id}`, hook: "subject-set-job" }, `job ${s.tuning_job_id}`)
        : s.created_by_email || who(s.created_by)) },
      { label: "Created", value: (s) => when(s.created_at) },
      { label: "Accuracy before → after", value: (s) => (s.metrics && "after_overall_accuracy" in s.metrics
        ? `${metric(s, "before_overall_accuracy")} → ${metric(s, "after_overall_accuracy")}` : "—") },
      { label: "Decided by", value: (s) => (s.decided_at ? s.decided_by_email || who(s.decided_by)
        : "—") },
      { label: "Decided", value: (s) => when(s.decided_at) },
      { label: "Meaning / reason", value: (s) => s.meaning || "—" },
    ], sets.value.data, { hookName: "subject-sets",
      rowHook: (s) => ({ setId: s.id, status: s.status, hook: "subject-set-row" }) }));
  }
  body.push(historyPlot);
  plots.push(historyPlot);
  plotInto(historyPlot, `/plots/subjects/${ctx.subjectId}/threshold-history`, {}, ctx.signal,
    { top: 80 });
  return h("section", { class: "panel", "aria-labelledby": "history-title" }, body);
}

function icfSection(ctx, plots) {
  const el = h("div", { class: "plot", hook: "subject-icf-plot", role: "img",
    "aria-label": "ICF values at the transitions and in steady walking, with the thresholds" });
  plots.push(el);
  plotInto(el, `/plots/subjects/${ctx.subjectId}/icf`, {}, ctx.signal, { top: 80 });
  return h("section", { class: "panel", "aria-labelledby": "icf-title" },
    h("h2", { id: "icf-title" }, "Features at the transitions (ICF) and the current thresholds"),
    h("p", { class: "muted small" }, "Each box is one feature of the subject's labelled trials: at "
      + "the transitions and in steady walking. A threshold separates them when it lies between."),
    el);
}

function progressText(job) {
  const p = job.progress || {};
  if (job.status === "queued") return "waiting";
  if (p.total) return `${p.iteration ?? 0} / ${p.total}`;
  return job.status === "succeeded" ? "done" : "—";
}

function jobsSection(result) {
  const body = [h("h2", { id: "jobs-title" }, "Recent tuning jobs")];
  if (result.status === "rejected") {
    body.push(failed(result.reason, "The tuning jobs"));
  } else if (!result.value.length) {
    body.push(h("p", { class: "muted", hook: "subject-jobs-none" }, "No tuning jobs yet. "
      + "Start one with the form below."));
  } else {
    body.push(table([
      { label: "Job", value: (j) => h("a", { href: `#/jobs/${j.id}`, hook: "subject-job-link" }, `job ${j.id}`) },
      { label: "Method", value: (j) => (METHODS[j.method] ? METHODS[j.method].short : j.method) },
      { label: "Pair", value: (j) => pairLabel(j.pair) },
      { label: "Status", value: (j) => jobBadge(j.status) },
      { label: "Progress", value: (j) => progressText(j), num: true },
      { label: "Created", value: (j) => when(j.created_at) },
    ], result.value, { hookName: "subject-jobs", rowHook: (j) => ({ jobId: j.id, status: j.status }) }));
  }
  return h("section", { class: "panel", "aria-labelledby": "jobs-title" }, body);
}

function tuneForm(ctx, trialsResult) {
  const title = h("h2", { id: "tune-title" }, "Tune thresholds");
  if (!ctx.hasRole("clinician")) {
    return h("section", { class: "panel", "aria-labelledby": "tune-title" }, title,
      h("p", { class: "muted", hook: "tune-observer-note" }, "Tuning jobs are started by a clinician. "
        + `You are logged in as ${ctx.user.role}: you can follow jobs and read their results.`));
  }
  const labelled = trialsResult.status === "fulfilled"
    ? trialsResult.value.filter((t) => t.label_count > 0) : [];
  const error = h("p", { class: "field-error", role: "alert", hook: "tune-error" });

  const methodInputs = Object.entries(METHODS).map(([key, m]) => {
    const input = h("input", { type: "radio", name: "method", value: key, hook: `tune-method-${key}`,
      checked: key === "bo" });
    return h("label", { class: "inline choice" }, input,
      h("span", {}, h("strong", {}, m.label), h("span", { class: "muted small block" }, m.explain)));
  });
  const pair = h("select", { name: "pair", hook: "tune-pair" },
    PAIRS.map((p) => h("option", { value: p }, p)),
    h("option", { value: ALL_PAIRS }, "All three pairs, one after another"));
  const pairHint = h("span", { class: "muted small", hook: "tune-pair-hint", "aria-live": "polite" },
    PAIR_HINTS.one);
  pair.addEventListener("change", () => {
    pairHint.textContent = pair.value === ALL_PAIRS ? PAIR_HINTS.all : PAIR_HINTS.one;
  });
  const iterations = h("input", { type: "number", name: "iterations", min: 1, max: 500, value: "30",
    required: true, hook: "tune-iterations", inputmode: "numeric" });
  const seed = h("input", { type: "number", name: "seed", min: 0, value: "0", required: true,
    hook: "tune-seed", inputmode: "numeric" });

  // The split: by default the server decides, exactly as the core's split_trials does.
  const splitDefault = h("input", { type: "radio", name: "split", value: "default", checked: true,
    hook: "tune-split-default" });
  const splitCustom = h("input", { type: "radio", name: "split", value: "custom",
    hook: "tune-split-custom", disabled: labelled.length < 2 });
  const boxes = labelled.map((t, i) => {
    const train = h("input", { type: "checkbox", name: `train-${t.id}`, checked: i < 2,
      hook: `tune-train-${t.id}` });
    const evaluate = h("input", { type: "checkbox", name: `eval-${t.id}`, checked: i >= 2,
      hook: `tune-eval-${t.id}` });
    train.addEventListener("change", () => { if (train.checked) evaluate.checked = false; });
    evaluate.addEventListener("change", () => { if (evaluate.checked) train.checked = false; });
    return { trial: t, train, evaluate };
  });
  const chooser = h("div", { class: "trial-chooser", hook: "tune-trials", hidden: true },
    h("table", { class: "data" },
      h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Trial"), h("th", { scope: "col" }, "Train"),
        h("th", { scope: "col" }, "Evaluate"))),
      h("tbody", {}, boxes.map((b) => h("tr", {},
        h("th", { scope: "row" }, b.trial.name || `Trial ${b.trial.number}`,
          h("span", { class: "muted small" }, ` · ${b.trial.label_count} labels`)),
        h("td", {}, h("label", { class: "inline" }, b.train, "Train",
          h("span", { class: "visually-hidden" }, ` on ${b.trial.name || `trial ${b.trial.number}`}`))),
        h("td", {}, h("label", { class: "inline" }, b.evaluate, "Evaluate",
          h("span", { class: "visually-hidden" }, ` on ${b.trial.name || `trial ${b.trial.number}`}`))))))),
    h("p", { class: "muted small" }, "A trial unticked in both columns is not used."));
  const syncSplit = () => { chooser.hidden = !splitCustom.checked; };
  splitDefault.addEventListener("change", syncSplit);
  splitCustom.addEventListener("change", syncSplit);

  const syncMethod = () => {
    const method = methodInputs.map((l) => l.querySelector("input")).find((i) => i.checked).value;
    iterations.disabled = method !== "bo";
  };
  methodInputs.forEach((l) => l.querySelector("input").addEventListener("change", syncMethod));

  const run = h("button", { type: "submit", class: "primary", hook: "tune-run" }, "Run tuning job");
  const form = h("form", { class: "tune-form", hook: "tune-form", "aria-labelledby": "tune-title",
    novalidate: true },
    h("fieldset", {}, h("legend", {}, "Method"), methodInputs),
    h("div", { class: "row" },
      h("label", {}, "Threshold pair", pair, pairHint),
      field("BO iterations", iterations, "Objective evaluations (BO only); default 30."),
      field("Random seed", seed, "Same seed, same trials: same result.")),
    h("fieldset", {}, h("legend", {}, "Training and evaluation trials"),
      h("label", { class: "inline choice" }, splitDefault, h("span", {},
        h("strong", {}, "Default split"), h("span", { class: "muted small block" },
          "Train on the trials holding the subject's first two walk → other transitions of the "
          + "pair (with one per trial: the first two labelled trials); evaluate on the rest."))),
      h("label", { class: "inline choice" }, splitCustom, h("span", {},
        h("strong", {}, "Choose the trials"), h("span", { class: "muted small block" },
          labelled.length < 2 ? "Needs at least two labelled trials."
            : "Pre-set to the first two labelled trials for training, the rest for evaluation."))),
      chooser),
    error,
    h("div", { class: "row" }, run));
  syncMethod();

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    error.textContent = "";
    const method = form.querySelector('input[name="method"]:checked').value;
    const body = { method, pair: pair.value, seed: Number(seed.value) };
    if (!Number.isInteger(body.seed) || body.seed < 0) {
      error.textContent = "The seed must be a whole number, 0 or more.";
      seed.focus();
      return;
    }
    if (method === "bo") {
      body.iterations = Number(iterations.value);
      if (!Number.isInteger(body.iterations) || body.iterations < 1 || body.iterations > 500) {
        error.textContent = "BO iterations must be a whole number from 1 to 500.";
        iterations.focus();
        return;
      }
    }
    if (splitCustom.checked) {
      body.train_trial_ids = boxes.filter((b) => b.train.checked).map((b) => b.trial.id);
      body.eval_trial_ids = boxes.filter((b) => b.evaluate.checked).map((b) => b.trial.id);
      if (!body.train_trial_ids.length) {
        error.textContent = "Tick at least one training trial, or use the default split.";
        return;
      }
    }
    try {
      const job = await busy(run, "Starting…", () =>
        api.post(`/subjects/${ctx.subjectId}/tuning-jobs`, body, { signal: ctx.signal }));
      ctx.navigate(`jobs/${job.id}`);
    } catch (err) {
      if (err.name !== "AbortError") error.textContent = err.message;
    }
  });
  return h("section", { class: "panel", "aria-labelledby": "tune-title" }, title,
    labelled.length ? null : h("p", { class: "muted" }, "Tuning needs labelled trials: label a "
      + "trial on its review page or during a live session first."),
    form);
}

export async function render(main, ctx) {
  const subjectId = Number(ctx.params[0]);
  const c = { ...ctx, subjectId };
  const opts = { signal: ctx.signal };
  const [subject, trials, sets, jobs, who] = await Promise.all([
    api.get(`/subjects/${subjectId}`, {}, opts),
    api.get(`/subjects/${subjectId}/trials`, {}, opts).then((v) => ({ status: "fulfilled", value: v }),
      (e) => ({ status: "rejected", reason: e })),
    api.requestFull("GET", `/subjects/${subjectId}/threshold-sets`, opts).then(
      (v) => ({ status: "fulfilled", value: v }), (e) => ({ status: "rejected", reason: e })),
    api.get(`/subjects/${subjectId}/tuning-jobs`, { limit: 10 }, opts).then(
      (v) => ({ status: "fulfilled", value: v }), (e) => ({ status: "rejected", reason: e })),
    people(ctx),
  ]);
  for (const r of [trials, sets, jobs]) {
    if (r.status === "rejected" && r.reason.name === "AbortError") throw r.reason;
  }
  const plots = [];
  replace(main, h("div", { class: "tuning subject-page" },
    header(subject, sets),
    h("div", { class: "grid-2" }, trialsSection(trials), approvedSection(sets)),
    historySection(sets, who, c, plots),
    icfSection(c, plots),
    h("div", { class: "grid-2" }, jobsSection(jobs), tuneForm(c, trials))));
  document.title = `${subject.code} · exotune`;
  return () => plots.forEach(purge);
}
