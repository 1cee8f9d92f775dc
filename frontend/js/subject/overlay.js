// The subject page's "Trials overlaid at a transition": every labelled instance of one
// transition in the subject's trials, aligned at its label, with the feature its rule judges
// marked and the thresholds in force (GET /plots/subjects/{id}/overlay). The figure is the
// server's; this module holds the controls and the text summary the server writes in its meta.

import { plotInto } from "../charts/plot.js";
import { TRANSITIONS, field, h } from "../dom.js";

const DEFAULT_TRANSITION = "W-SA";
const DEFAULT_WINDOW_S = 3;

function setOption(s) {
  return h("option", { value: String(s.id) }, `v${s.version} (${s.status}, ${s.source_method})`);
}

/** The controls: transition, window either side of the label, a set to compare with. */
function controls(sets) {
  const transition = h("select", { name: "overlay-transition", hook: "overlay-transition" },
    TRANSITIONS.map((t) => h("option", { value: t, selected: t === DEFAULT_TRANSITION }, t)));
  const windowS = h("input", { type: "number", name: "overlay-window", hook: "overlay-window",
    min: "0.5", max: "10", step: "0.5", value: String(DEFAULT_WINDOW_S), inputmode: "decimal" });
  const listed = sets.status === "fulfilled" ? sets.value.data : [];
  const compare = h("select", { name: "overlay-compare", hook: "overlay-compare" },
    h("option", { value: "" }, "none"), listed.map(setOption));
  return { transition, windowS, compare };
}

/** The section; `plots` collects the figure's element for purging when the page goes. */
export function overlaySection(ctx, sets, plots) {
  const c = controls(sets);
  const plot = h("div", { class: "plot overlay-plot", hook: "overlay-plot", role: "img",
    "aria-label": "Trials overlaid at a transition" });
  const summary = h("p", { class: "overlay-summary", hook: "overlay-summary", "aria-live": "polite" });
  plots.push(plot);
  let pending = null;
  ctx.signal.addEventListener("abort", () => { if (pending) pending.abort(); }, { once: true });

  async function draw() {
    if (pending) pending.abort();
    const controller = new AbortController();
    pending = controller;
    const windowS = Number(c.windowS.value);
    const query = { transition: c.transition.value, window_s: Number.isFinite(windowS) ? windowS : DEFAULT_WINDOW_S };
    if (c.compare.value) query.compare_threshold_set_id = c.compare.value;
    summary.textContent = "";
    await plotInto(plot, `/plots/subjects/${ctx.subjectId}/overlay`, query, controller.signal, { top: 80 });
    if (controller.signal.aborted) return;
    const meta = plot.dataset.drawn === "true" && plot.layout ? plot.layout.meta || {} : {};
    const label = meta.summary
      ? `${c.transition.value} instances of ${meta.subject} overlaid at their labels. ${meta.summary}`
      : `Trials overlaid at ${c.transition.value}: no figure`;
    plot.setAttribute("aria-label", label);
    summary.textContent = meta.summary || "";
  }

  for (const el of [c.transition, c.windowS, c.compare]) el.addEventListener("change", () => void draw());
  void draw();
  return h("section", { class: "panel", "aria-labelledby": "overlay-title", hook: "subject-overlay" },
    h("h2", { id: "overlay-title" }, "Trials overlaid at a transition"),
    h("p", { class: "muted small" }, "Every labelled instance of one transition in the subject's "
      + "trials, aligned at its label (t = 0), one colour per trial. The large marker on each curve "
      + "is the feature the transition's rule judges in its transition cycle; the lines are the "
      + "thresholds in force (solid) and the compared set (dashed)."),
    h("div", { class: "overlay-controls" },
      field("Transition", c.transition),
      field("Window either side (s)", c.windowS, "0.5–10 s"),
      field("Compare with", c.compare, "a threshold set of this subject, drawn dashed")),
    summary,
    plot);
}
