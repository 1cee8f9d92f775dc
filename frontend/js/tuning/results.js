// What a finished tuning job found: the summary with the verdict on unseen trials, the BO
// surrogate vs the grid (or the GSA grid), accuracy, false switches and time in a wrong mode
// before/after (tables and plot), and the ICF with old vs new thresholds. Used by views/job.js.

import { plotInto } from "../charts/plot.js";
import { TRANSITIONS, h, replace, table } from "../dom.js";
import { PROOF_BASIS, num, perMinute, percent, secondsText, verdictLine } from "./terms.js";

/** Less wrong-mode time than this (s) is no change (core.tuning.proof.WRONG_MODE_TOLERANCE_S). */
const WRONG_MODE_TOLERANCE_S = 0.05;

/** Where a result's before/after were measured, for captions ("on the evaluation trials"). */
function where(result) {
  return (result.proof && PROOF_BASIS[result.proof.basis]) || "on the evaluation trials";
}

/** A definition list of [term, value] pairs (falsy pairs are left out). */
export function facts(pairs) {
  return h("dl", { class: "facts" }, pairs.filter(Boolean).map(([k, v]) =>
    h("div", {}, h("dt", {}, k), h("dd", {}, v))));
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
    caption: `Detected transitions ${where(result)}, before and after tuning` });
}

/** A change of a "lower is better" figure in words: better ↓, worse ↑ or same. */
function lowerIsBetter(b, a, tolerance, text) {
  if (b === null || b === undefined || a === null || a === undefined) {
    return h("span", { class: "muted" }, "—");
  }
  const d = a - b;
  if (Math.abs(d) <= tolerance) return h("span", { class: "muted" }, "same");
  return h("strong", { class: d < 0 ? "better" : "worse" },
    `${d < 0 ? "better ↓ −" : "worse ↑ +"}${text(Math.abs(d))}`);
}

/** What the subject would feel before → after: false switches and time in a wrong mode. */
function feelTable(result) {
  const fs = (r) => (r && r.false_switches) || null;
  const wm = (r) => (r && r.wrong_mode) || null;
  const rows = [
    { measure: "false_switches", name: "False switches", b: fs(result.before), a: fs(result.after),
      shown: (f) => (f ? `${f.count} (${perMinute(f.per_min)})` : "—"),
      change: (b, a) => lowerIsBetter(b && b.count, a && a.count, 0, (d) => `${d}`) },
    { measure: "wrong_mode", name: "Time in a wrong mode", b: wm(result.before), a: wm(result.after),
      shown: (w) => (w ? `${secondsText(w.s)}${w.pct === null || w.pct === undefined ? ""
        : ` (${Number(w.pct).toFixed(1)} %)`}` : "—"),
      change: (b, a) => lowerIsBetter(b && b.s, a && a.s, WRONG_MODE_TOLERANCE_S,
        (d) => secondsText(d)) },
  ];
  return table([
    { label: "What the subject feels", value: (r) => h("strong", {}, r.name) },
    { label: "Before (current)", value: (r) => r.shown(r.b), num: true },
    { label: "After (tuned)", value: (r) => r.shown(r.a), num: true },
    { label: "Change", value: (r) => r.change(r.b, r.a) },
  ], rows, { hookName: "job-feel-table", rowHook: (r) => ({ measure: r.measure }),
    caption: `False switches (per minute of labelled time) and time in a wrong mode ${where(result)}` });
}

/** A job of all three pairs: per pair that ran, its thresholds before → after, J and notes. */
function pairsTable(r) {
  const pairs = r.results || [];
  // Each pair starts from the previous pair's result, the first from the job's base set.
  const starts = pairs.map((p, k) => (k ? pairs[k - 1].thresholds.thresholds : null));
  const values = (p, start) => {
    const [go, back] = p.pair.split("/");
    const before = start || (r.base_thresholds && r.base_thresholds.thresholds);
    const shown = (t) => `${t} ${before ? `${num(before[t])} → ` : ""}${num(p.thresholds.thresholds[t])}`;
    return `${shown(go)}; ${shown(back)}`;
  };
  return table([
    { label: "Order", value: (row) => String(row.k + 1), num: true },
    { label: "Pair", value: (row) => h("strong", {}, row.p.pair) },
    { label: "Thresholds", value: (row) => values(row.p, starts[row.k]) },
    { label: "Evaluations", value: (row) => String(row.p.evaluations), num: true },
    { label: "J of its proposed thresholds", num: true,
      value: (row) => (row.p.best_j === null ? "—" : Number(row.p.best_j).toPrecision(4)) },
    { label: "Notes", value: (row) => (row.p.notes && row.p.notes.length
      ? h("ul", { class: "notes" }, row.p.notes.map((n) => h("li", {}, n)))
      : h("span", { class: "muted" }, "—")) },
  ], pairs.map((p, k) => ({ p, k })), { hookName: "job-pairs-table",
    rowHook: (row) => ({ pair: row.p.pair }),
    caption: "The pairs in the order they were tuned; each starts from the previous one's result" });
}

/** "a → b" of a result's before/after through `pick` and `format` (— without them). */
export function beforeAfter(r, pick, format) {
  if (!r || !r.before || !r.after) return h("span", { class: "muted" }, "—");
  return `${format(pick(r.before))} → ${format(pick(r.after))}`;
}

/**
 * The "Result" panel: the verdict on unseen trials, evaluations, search time, J, accuracy,
 * false switches and wrong-mode time before → after, notes, staleness.
 */
export function summaryPanel(job, trialName) {
  const r = job.result;
  // The core names a server trial "trial <id>": show the subject's own trial names.
  const evalNames = ((r.before && r.before.trials) || []).map((t) => {
    const found = /^trial (\d+)$/.exec(t.name || "");
    return found ? trialName(Number(found[1])) : t.name;
  }).filter(Boolean);
  const proof = r.proof || null;
  const feel = r.before && r.before.false_switches;
  return h("section", { class: "panel", hook: "job-summary", "aria-labelledby": "job-summary-title" },
    h("h2", { id: "job-summary-title" }, "Result"),
    proof ? verdictLine(proof.offered, proof.reason, "job-verdict") : null,
    facts([
      ["Objective evaluations", String(r.evaluations)],
      ["Search time", `${Number(r.seconds).toFixed(1)} s`],
      r.results ? ["Pairs tuned", `${(r.ran || []).join(" → ") || "none"}`
        + (r.stopped ? " (stopped before the end)" : "")]
        : ["J of the proposed thresholds", r.best_j === null ? "—" : Number(r.best_j).toPrecision(4)],
      [`Overall accuracy ${where(r)}`, beforeAfter(r, (x) => x && x.overall && x.overall.accuracy, percent)],
      feel && ["False switches", beforeAfter(r, (x) => x && x.false_switches.per_min, perMinute)],
      feel && ["Time in a wrong mode", beforeAfter(r, (x) => x && x.wrong_mode.s, secondsText)],
      [proof ? "Unseen trials" : "Evaluation trials", evalNames.length ? evalNames.join(", ")
        : "none"],
      proof && ["Proven", PROOF_BASIS[proof.basis] || proof.basis],
    ]),
    proof && proof.notes && proof.notes.length
      ? h("ul", { class: "notes", hook: "job-proof-notes" }, proof.notes.map((n) => h("li", {}, n)))
      : null,
    r.notes && r.notes.length ? h("ul", { class: "notes" }, r.notes.map((n) => h("li", {}, n))) : null,
    r.results ? h("h3", {}, "Per pair") : null,
    r.results ? pairsTable(r) : null,
    job.stale ? h("p", { class: "banner info", hook: "job-stale" }, "Labels of the trials this job "
      + "used have changed since it ran: its result may not match the current labels.") : null,
  );
}

/**
 * The plot panels of a succeeded job. `page` is {ctx, plots} (every plot element is pushed to
 * `plots`, to be purged); `baseline` is {id, values, caption} of the replaced thresholds, or null.
 */
export function resultPanels(page, { job, subject, proposed, baseline }) {
  const { ctx, plots } = page;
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
    h("h2", { id: "job-surface-title" }, ({ sba: "Objective surface", gsa: "Objective J over the grid" }[
      job.method] || "BO surrogate and acquisition vs the grid search")
      + (job.result && job.result.results && job.method !== "sba" ? ", one row per pair" : "")),
    job.method === "sba" ? null : h("p", { class: "muted small" }, "J is the tuning error on the "
      + "training trials (lower is better). The grid shows J everywhere; BO models it from its "
      + "samples (numbered in order)."),
    surface));

  const acc = h("div", { class: "plot", hook: "job-accuracy-plot", role: "img",
    "aria-label": "Accuracy per transition before and after tuning" });
  plots.push(acc);
  plotInto(acc, `/plots/tuning-jobs/${job.id}/accuracy`, {}, ctx.signal);
  out.push(h("section", { class: "panel", "aria-labelledby": "job-acc-title" },
    h("h2", { id: "job-acc-title" }, "Accuracy, false switches and time in a wrong mode, before and after"),
    h("div", { class: "grid-2" }, h("div", { class: "stack" }, accuracyTable(job.result),
      job.result.before && job.result.before.false_switches ? feelTable(job.result) : null), acc)));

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
