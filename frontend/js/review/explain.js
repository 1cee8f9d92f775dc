// The trial review's "Why?" panel: for each labelled transition the FSM missed or detected late,
// and each false switch, the server's one-line explanation (which event the FSM judged, its ICF
// value against the threshold in force: "ICF-1 = 47.9° < W-SA 50.52° at MHF 12.41 s"). With a
// second set to compare with, its explanation stands beside, in a second column, for the same
// labelled transition. The explanations come with the timeline (layout.meta.explanations and
// meta.compare; docs/api.md), times from the trial's start.

import { badge, h, replace, table } from "../dom.js";
import { modeName, sec } from "./common.js";

const OUTCOMES = {
  detected: { text: "detected", kind: "ok" },
  missed: { text: "missed", kind: "bad" },
  late: { text: "late", kind: "warn" },
  false_switch: { text: "false switch", kind: "bad" },
};
const SAME_S = 0.011; // one sample at 100 Hz, and rounding: the same label or switch

/** What a finding is about: a labelled transition (by its time) or a switch (by its time). */
function keyOf(e) {
  return e.outcome === "false_switch" ? `switch ${e.from} ${e.to}` : `label ${e.transition}`;
}

/** The rows: each finding of either set that is not a detection, the other set's beside it. */
export function explanationRows(shown, compare) {
  const find = (list, e) => list.find((x) => keyOf(x) === keyOf(e) && Math.abs(x.t - e.t) <= SAME_S);
  const rows = shown.filter((e) => e.outcome !== "detected")
    .map((e) => ({ t: e.t, e, cells: [e, compare ? find(compare, e) : undefined] }));
  for (const e of compare || []) {
    if (e.outcome === "detected") continue;
    const mine = find(shown, e);
    if (mine && mine.outcome !== "detected") continue; // its row is there already
    rows.push({ t: e.t, e, cells: [mine, e] });
  }
  return rows.sort((a, b) => a.t - b.t);
}

function whatText(e) {
  return e.outcome === "false_switch"
    ? `${modeName(e.from)} → ${modeName(e.to)}, not labelled`
    : `${e.transition} labelled (${modeName(e.from)} → ${modeName(e.to)})`;
}

/** One set's cell: the outcome in words (never colour alone) and the explanation. */
function cell(e, isSwitch) {
  if (!e) {
    return h("span", { class: "muted" }, isSwitch ? "no such switch with these thresholds" : "—");
  }
  const outcome = OUTCOMES[e.outcome] || { text: e.outcome, kind: "neutral" };
  return h("span", { class: "review-why", hook: "trial-why-text", dataset: { outcome: e.outcome } },
    badge(outcome.text, outcome.kind), " ", e.text);
}

/** The "Why?" panel. `page` is {state, timeline}; render() follows every timeline load. */
export function createExplain(page) {
  const { state } = page;
  const el = h("div", { hook: "trial-explanations", "aria-live": "polite" });

  let drawn = null; // what the panel shows: a zoom brings the same explanations again

  function render(meta) {
    const shown = meta.explanations || [];
    const compare = meta.compare ? meta.compare.explanations : null;
    const captions = [meta.threshold_set ? meta.threshold_set.caption : "these thresholds"];
    if (meta.compare) captions.push(meta.compare.threshold_set.caption);
    const key = JSON.stringify([shown, compare, captions, state.origin]);
    if (key === drawn) return; // keep the focus on a time button that asked for the zoom
    drawn = key;
    if (state.origin === null || (!shown.length && !compare)) {
      replace(el, h("p", { class: "muted small" }, "No labelled transitions to explain."));
      return;
    }
    const rows = explanationRows(shown, compare);
    if (!rows.length) {
      replace(el, h("p", { class: "small", hook: "trial-why-none" },
        `With ${captions.join(" and with ")}, every labelled transition is detected in its `
        + "window and no switch is false."));
      return;
    }
    const columns = [
      { label: "At", value: (r) => h("button", { type: "button", class: "small-button",
        "aria-label": `Show ${sec(r.t)} on the timeline`,
        onclick: () => page.timeline.showWindow([r.t - 4, r.t + 4]) }, sec(r.t)), num: true },
      { label: "What", value: (r) => whatText(r.e) },
      ...captions.map((caption, k) => ({ label: `Why, with ${caption}`,
        value: (r) => cell(r.cells[k], r.e.outcome === "false_switch") })),
    ];
    const out = table(columns, rows, { hookName: "trial-why-table",
      rowHook: (r) => ({ outcome: r.e.outcome, transition: r.e.transition || "", t: r.t.toFixed(2) }),
      caption: "Missed: no switch of this kind within the detection window; late: the switch "
        + "came after it; false switch: a mode change no label explains. Each line names the event "
        + "the FSM judged, its ICF value and the threshold in force." });
    out.classList.add("review-why-table");
    if (compare) out.classList.add("review-why-compare");
    replace(el, out);
  }

  /** The explanation (with the thresholds shown) of a finding in [t0, t1], for the toolbar. */
  function within(t0, t1) {
    const meta = state.figure && state.figure.layout.meta;
    const list = (meta && meta.explanations) || [];
    return list.find((e) => e.outcome !== "detected" && e.t >= t0 - SAME_S && e.t <= t1 + SAME_S);
  }

  return { el, render, within };
}
