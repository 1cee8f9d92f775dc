// Subject: who (code, exoskeleton), trials, the approved thresholds and their history, ICF plot,
// recent tuning jobs and the form that starts one (clinician and above; js/tuning/tune-form.js).

import * as api from "../api.js";
import { plotInto, purge } from "../charts/plot.js";
import { TRANSITIONS, badge, empty, h, replace, table, when } from "../dom.js";
import { people } from "../people.js";
import { PROOF_BASIS, accuracyBasis, accuracyText, jobBadge, methodShort, num, pairLabel, perMinute, percent,
  secondsText, setBadge, unitOf } from "../tuning/terms.js";
import { tunePanel } from "../tuning/tune-form.js";
import { overlaySection } from "../subject/overlay.js";

const TRIAL_KIND = { recording: "warn", stopped: "neutral", imported: "neutral" };

/** A section's content, or the readable reason it could not be loaded. */
function failed(err, what) {
  return h("p", { class: "field-error", role: "alert", hook: "subject-section-error" },
    `${what} could not be loaded: ${err.message}`);
}

function thresholdRows(document) {
  const values = (document && document.thresholds) || {};
  return TRANSITIONS.map((t) => ({ transition: t, value: values[t] }));
}

function thresholdsTable(document, hookName) {
  return table([
    { label: "Transition", value: (r) => h("strong", {}, r.transition) },
    { label: "Threshold", value: (r) => num(r.value), num: true },
    { label: "Unit", value: (r) => unitOf(r.transition) },
  ], thresholdRows(document), { hookName, rowHook: (r) => ({ transition: r.transition }) });
}

function header(subject, sets) {
  // One accuracy (docs/api.md "Accuracy"): filled in once measured (render() asks for it).
  const accuracy = h("span", { hook: "subject-accuracy-cell" },
    h("span", { class: "muted small", hook: "subject-accuracy-pending" }, "measuring…"));
  const approved = subject.approved_version !== null && subject.approved_version !== undefined
    ? h("span", {}, `version ${subject.approved_version} `, badge("approved", "ok"))
    : h("span", { class: "muted" }, "none yet (Table I defaults)");
  const facts = [
    ["Exoskeleton", subject.exo_model],
    ["Height", subject.height_cm ? `${subject.height_cm} cm` : "—"],
    ["Weight", subject.weight_kg ? `${subject.weight_kg} kg` : "—"],
    ["Approved thresholds", approved],
    ["Accuracy (what the device runs)", accuracy],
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

/** What the device runs, over every labelled trial (`GET /subjects/{id}?accuracy=true`). */
function accuracyContent(a) {
  const text = accuracyText(a);
  if (!text) return h("span", { class: "muted", hook: "subject-accuracy" }, "no labelled trials yet");
  return h("span", { hook: "subject-accuracy" }, text,
    h("span", { class: "muted small subject-accuracy-basis", hook: "subject-accuracy-basis" },
      accuracyBasis(a)));
}

/** Measure the subject's accuracy after the page is drawn (it replays the labelled trials). */
async function fillAccuracy(main, subjectId, opts) {
  const cell = () => main.querySelector('[data-hook="subject-accuracy-cell"]');
  try {
    const measured = await api.get(`/subjects/${subjectId}`, { accuracy: true }, opts);
    if (cell()) replace(cell(), accuracyContent(measured.accuracy));
  } catch (err) {
    if (err.name === "AbortError") return;
    if (cell()) replace(cell(), h("span", { class: "muted", title: err.message }, "not measured"));
  }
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

/** Where a set's before → after were measured, in words (a set without a verdict: its job's split). */
function provenOn(metrics) {
  const m = metrics || {};
  if (m.proof_basis) return PROOF_BASIS[m.proof_basis] || m.proof_basis;
  return "after_overall_accuracy" in m ? "on the job's evaluation trials" : "—";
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
    const has = (s, key) => Boolean(s.metrics) && key in s.metrics;
    body.push(table([
      { label: "Version", value: (s) => `v${s.version}`, num: true },
      // A set its job did not offer says so beside its status (approving it needs a confirmation).
      { label: "Status", value: (s) => (has(s, "offered") && s.metrics.offered === false
        ? [setBadge(s.status), " ", h("span", { hook: "subject-set-not-offered" },
          badge(s.status === "proposed" ? "not offered" : "was not offered", "bad"))]
        : setBadge(s.status)) },
      { label: "Method", value: (s) => methodShort(s.source_method) },
      { label: "Proposed by", value: (s) => (s.tuning_job_id
        ? h("a", { href: `#/jobs/${s.tuning_job_id}`, hook: "subject-set-job" }, `job ${s.tuning_job_id}`)
        : s.created_by_email || who(s.created_by)) },
      { label: "Created", value: (s) => when(s.created_at) },
      // Before → after on the trials the set's verdict was proven on, named in the "Proven" column.
      { label: "Accuracy before → after", value: (s) => (has(s, "after_overall_accuracy")
        ? h("span", { hook: "subject-set-accuracy" },
          `${metric(s, "before_overall_accuracy")} → ${metric(s, "after_overall_accuracy")}`) : "—") },
      { label: "False switches before → after", value: (s) => (has(s, "after_false_switches_per_min")
        ? h("span", { hook: "subject-set-false-switches" }, `${perMinute(s.metrics.before_false_switches_per_min)} → `
          + `${perMinute(s.metrics.after_false_switches_per_min)}`) : "—") },
      { label: "Time in a wrong mode before → after", value: (s) => (has(s, "after_wrong_mode_s")
        ? h("span", { hook: "subject-set-wrong-mode" }, `${secondsText(s.metrics.before_wrong_mode_s)} → `
          + `${secondsText(s.metrics.after_wrong_mode_s)}`) : "—") },
      { label: "Proven", value: (s) => h("span", { hook: "subject-set-basis" }, provenOn(s.metrics)) },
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
      { label: "Method", value: (j) => methodShort(j.method) },
      { label: "Pair", value: (j) => pairLabel(j.pair) },
      { label: "Status", value: (j) => jobBadge(j.status) },
      { label: "Progress", value: (j) => progressText(j), num: true },
      { label: "Created", value: (j) => when(j.created_at) },
    ], result.value, { hookName: "subject-jobs", rowHook: (j) => ({ jobId: j.id, status: j.status }) }));
  }
  return h("section", { class: "panel", "aria-labelledby": "jobs-title" }, body);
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
    overlaySection(c, sets, plots),
    h("div", { class: "grid-2" }, jobsSection(jobs), tunePanel(c, trials))));
  document.title = `${subject.code} · exotune`;
  void fillAccuracy(main, subjectId, opts);
  return () => plots.forEach(purge);
}
