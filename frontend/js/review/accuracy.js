// The trial review's evaluation: accuracy and mean delay per transition with the chosen
// threshold set (or the Table I defaults), what the subject feels (false switches, time in a
// wrong mode), and the labelled transitions the FSM detected or missed.

import * as api from "../api.js";
import { TRANSITIONS, badge, h, replace, table } from "../dom.js";
import { isAbort, modeName, sec, signed } from "./common.js";

/** The evaluation panel of the review page. `page` is {ctx, trialId, state, controllerFor, timeline}. */
export function createAccuracy(page) {
  const { ctx, trialId, state } = page;
  const accuracyEl = h("div", { hook: "trial-evaluation" });
  const detectionsEl = h("div", { hook: "trial-detections" });
  let lastReport = null;
  let explainedKey = null; // explanationsKey() of the Why column drawn

  async function load() {
    if (ctx.signal.aborted) return;
    const seq = ++state.seq.evaluation;
    const query = state.setId !== null ? { threshold_set_id: state.setId } : {};
    accuracyEl.setAttribute("aria-busy", "true");
    try {
      const report = await api.get(`/trials/${trialId}/evaluation`, query,
        { signal: page.controllerFor("evaluation") });
      if (seq !== state.seq.evaluation) return;
      replace(accuracyEl, accuracyTable(report), feelTable(report));
      lastReport = report;
      explainedKey = explanationsKey();
      replace(detectionsEl, detectionsTable(report));
    } catch (err) {
      if (isAbort(err) || seq !== state.seq.evaluation) return;
      const next = err.status === 409 && /no labels/i.test(err.message)
        ? " Add labels below, or label the trial on the live page while it is recorded." : "";
      replace(accuracyEl, h("p", { class: "review-error", hook: "trial-evaluation-error", role: "status" },
        `No evaluation: ${err.message}${next}`));
      lastReport = null;
      replace(detectionsEl);
    } finally {
      if (seq === state.seq.evaluation) accuracyEl.removeAttribute("aria-busy");
    }
  }

  function accuracyTable(report) {
    const detections = (report.trials && report.trials[0] ? report.trials[0].detections : []);
    const rows = TRANSITIONS.map((t) => {
      const counts = report.transitions[t] || { correct: 0, total: 0, accuracy: null };
      const delays = detections.filter((d) => d.transition === t && d.detected && d.delay_s !== null)
        .map((d) => d.delay_s);
      return { t, ...counts, delay: delays.length ? delays.reduce((a, b) => a + b, 0) / delays.length : null };
    });
    const pctText = (a) => (a === null || a === undefined ? "—" : `${a.toFixed(1)} %`);
    const grade = (r) => (r.total === 0 ? badge("none labelled", "neutral")
      : badge(pctText(r.accuracy), r.accuracy >= 99.95 ? "ok" : r.accuracy >= 50 ? "warn" : "bad"));
    const out = table([
      { label: "Transition", value: (r) => h("strong", {}, r.t) },
      { label: "Detected / total", value: (r) => `${r.correct} / ${r.total}`, num: true },
      { label: "Accuracy", value: grade, num: true },
      { label: "Mean delay", value: (r) => (r.delay === null ? "—" : signed(r.delay)), num: true },
    ], rows, { hookName: "trial-accuracy", rowHook: (r) => ({ transition: r.t }),
      caption: `FSM replay with ${report.threshold_set.source === "table_i" ? "the Table I defaults"
        : `threshold set v${report.threshold_set.version}`} on this trial; detection window `
        + `${sec(report.trials[0].window_s)}.` });
    out.dataset.thresholdSet = report.threshold_set.id === null ? "table_i" : String(report.threshold_set.id);
    const o = report.overall;
    out.append(h("tfoot", {}, h("tr", { hook: "trial-accuracy-overall" }, h("th", { scope: "row" }, "All"),
      h("td", { class: "num" }, `${o.correct} / ${o.total}`), h("td", { class: "num" }, pctText(o.accuracy)),
      h("td", {}))));
    return out;
  }

  /** False switches (count, per minute, from → to) and time in a wrong mode (overall, per mode). */
  function feelTable(report) {
    const fs = report.false_switches;
    const wm = report.wrong_mode;
    if (!fs || !wm) return null; // an older server
    const pctText = (p) => (p === null || p === undefined ? "" : ` (${p.toFixed(1)} % of the labelled time)`);
    const changes = (fs.by_change || []).map((c) => `${modeName(c.from)} → ${modeName(c.to)}: ${c.count}`);
    const modes = Object.entries(wm.by_mode || {}).filter(([, m]) => m.s > 0)
      .map(([mode, m]) => `labelled ${modeName(mode)}: ${sec(m.s)}`);
    const rows = [
      { measure: "false_switches", name: "False switches",
        value: `${fs.count}${fs.per_min === null ? "" : ` (${fs.per_min.toFixed(2)} per minute)`}`,
        detail: changes.join("; ") || "none" },
      { measure: "wrong_mode", name: "Time in a wrong mode", value: `${sec(wm.s)}${pctText(wm.pct)}`,
        detail: modes.join("; ") || "none" },
    ];
    const out = table([
      { label: "What the subject feels", value: (r) => h("strong", {}, r.name) },
      { label: "This trial", value: (r) => r.value, num: true },
      { label: "Where", value: (r) => h("span", { class: "small" }, r.detail) },
    ], rows, { hookName: "trial-feel", rowHook: (r) => ({ measure: r.measure }),
      caption: `A false switch is an FSM mode change that matches no labelled transition; labelled time ${sec(report.labelled_s || 0)}.` });
    out.classList.add("review-feel");
    return out;
  }

  /** The timeline's explanation of a labelled transition (same thresholds), if it has come. */
  function explanationOf(d, origin) {
    const meta = state.figure && state.figure.layout.meta;
    const shown = meta && meta.threshold_set ? meta.threshold_set.id : undefined;
    if (!meta || shown !== reportSetId(lastReport)) return null;
    const t = d.gt_time_s - origin;
    return (meta.explanations || []).find((e) => e.outcome !== "false_switch"
      && e.transition === d.transition && Math.abs(e.t - t) <= 0.011) || null;
  }

  function whyCell(d, origin) {
    const e = explanationOf(d, origin);
    if (d.detected) return e ? h("span", { class: "small muted" }, e.decisions.length ? e.decisions[0].text : "") : "";
    return e ? h("span", { class: "small review-why", hook: "trial-detection-why" }, e.text)
      : h("span", { class: "small muted" }, "…");
  }

  function detectionsTable(report) {
    const trialReport = report.trials && report.trials[0];
    const detections = trialReport ? trialReport.detections : [];
    if (!detections.length) return h("p", { class: "muted small" }, "No labelled transitions.");
    // From the trial's start (GET /trials/{id} time_origin_s: known before anything loads).
    const origin = state.origin !== null ? state.origin : 0;
    return [h("h3", {}, "Labelled transitions"), table([
      { label: "Transition", value: (d) => d.transition },
      { label: "Labelled at", value: (d) => sec(d.gt_time_s - origin), num: true },
      { label: "FSM", value: (d) => (d.detected ? badge("detected", "ok") : badge("missed", "bad")) },
      { label: "Delay", value: (d) => (d.delay_s === null ? "—" : signed(d.delay_s)), num: true },
      { label: "Why", value: (d) => whyCell(d, origin) },
      { label: "", value: (d) => h("button", { type: "button", class: "small-button",
        "aria-label": `Show the ${d.transition} labelled at ${sec(d.gt_time_s - origin)}`,
        onclick: () => page.timeline.showWindow([d.gt_time_s - origin - 4, d.gt_time_s - origin + 4]) },
      "Show") },
    ], detections, { hookName: "trial-detection-table", rowHook: (d) => ({ transition: d.transition }) })];
  }

  /** What the Why column was drawn from: the timeline's set and explanations. */
  function explanationsKey() {
    const meta = state.figure && state.figure.layout.meta;
    return JSON.stringify([meta && meta.threshold_set, meta && meta.explanations]);
  }

  /** The timeline came (with its explanations): fill the Why column, if they changed. */
  function explained() {
    const key = explanationsKey();
    if (!lastReport || key === explainedKey) return; // a zoom: keep the table (and its focus)
    explainedKey = key;
    replace(detectionsEl, detectionsTable(lastReport));
  }

  return { accuracyEl, detectionsEl, load, explained };
}

/** The threshold set id of an evaluation report (null: Table I), as the timeline's meta has it. */
function reportSetId(report) {
  return report && report.threshold_set ? report.threshold_set.id : undefined;
}
