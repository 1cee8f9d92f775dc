// The trial review's timeline: the server's figure (θ, θ̇, GRF, events, GT vs FSM bands) with the
// labels drawn on it (review/timeline-figure.js), the windowed re-request after zoom/pan, and
// the jumps between disagreements of labels and FSM.

import * as api from "../api.js";
import { drawFigure, purge } from "../charts/plot.js";
import { empty, h, replace } from "../dom.js";
import { isAbort, modeName, sec } from "./common.js";
import { MARKS_NAME, composeFigure, draggedShape, rangeOf } from "./timeline-figure.js";

const ZOOM_FETCH_MS = 250;     // debounce of the windowed re-request after zoom/pan

/** "6,390 samples; showing 1 in 3 samples of 0.00 s – 63.89 s. FSM replay with …." */
function shownText(meta) {
  return `${(meta.n_samples || 0).toLocaleString()} samples; showing `
    + `${meta.step === 1 ? "every sample" : `1 in ${meta.step} samples`} of ${sec(meta.window_s[0])} – `
    + `${sec(meta.window_s[1])}. ${meta.threshold_set ? `FSM replay with ${meta.threshold_set.caption}.` : ""}`;
}

/**
 * The timeline of the review page. `page` is {ctx, trialId, subject, state, controllerFor,
 * labels, …}; the label list (page.labels) is called back when a label is clicked or dragged.
 */
export function createTimeline(page) {
  const { ctx, trialId, subject, state } = page;
  const plotEl = h("div", { class: "plot review-plot", hook: "trial-timeline" });
  const plotStatus = h("p", { class: "muted small review-status", hook: "trial-timeline-status",
    "aria-live": "polite" });
  const plotMessage = h("div", { hook: "trial-timeline-message" });
  const where = h("span", { hook: "trial-disagreement", class: "review-where", "aria-live": "polite" },
    "Disagreements: loading…");
  const prevBtn = h("button", { type: "button", hook: "trial-prev", onclick: () => jump(-1) },
    "◀ Previous", h("kbd", {}, "P"));
  const nextBtn = h("button", { type: "button", hook: "trial-next", onclick: () => jump(1) },
    "Next", h("kbd", {}, "N"), " ▶");
  const wholeBtn = h("button", { type: "button", hook: "trial-whole", onclick: () => showWindow(null) },
    "Whole trial");

  const active = () => state.labels.filter((l) => !l.deleted_at);

  function maxPoints() {
    return Math.max(800, Math.min(4000, Math.round((plotEl.clientWidth || 1200) * 2)));
  }

  async function load(view) {
    if (ctx.signal.aborted) return;
    const seq = ++state.seq.timeline;
    const query = { max_points: maxPoints() };
    if (state.setId !== null) query.threshold_set_id = state.setId;
    else query.table_i = true;
    if (state.compareId === "table_i") query.compare_table_i = true;
    else if (state.compareId !== null) query.compare_threshold_set_id = state.compareId;
    if (view) { query.t0 = view[0].toFixed(3); query.t1 = view[1].toFixed(3); }
    plotEl.dataset.maxPoints = String(query.max_points);
    plotStatus.textContent = view ? `Loading ${sec(view[0])} – ${sec(view[1])}…` : "Loading the timeline…";
    plotEl.dataset.loading = "true";
    try {
      const figure = await api.get(`/plots/trials/${trialId}/timeline`, query,
        { signal: page.controllerFor("timeline") });
      if (seq !== state.seq.timeline) return;
      const meta = figure.layout.meta || {};
      state.figure = figure;
      state.origin = meta.time_origin_s;
      if (!view) state.duration = meta.window_s[1];
      state.view = view;
      state.disagreements = meta.disagreements || [];
      replace(plotMessage);
      page.explain.render(meta);
      page.accuracy.explained();
      await draw();
      plotStatus.textContent = shownText(meta);
      updateWhere();
      if (state.labels.length || state.origin !== null) page.labels.render();
      plotEl.dataset.loading = "false";
    } catch (err) {
      if (isAbort(err) || seq !== state.seq.timeline) return;
      plotStatus.textContent = "";
      plotEl.dataset.loading = "false";
      if (err.status === 409 && !state.figure) {
        showNoSamples();
      } else {
        replace(plotMessage, h("p", { class: "field-error", hook: "trial-timeline-error", role: "alert" },
          `The timeline could not be drawn: ${err.message}`));
      }
    }
  }

  /** A trial without samples: say so, and offer the live page and the subject page. */
  function showNoSamples() {
    purge(plotEl);
    plotEl.hidden = true;
    replace(plotMessage, empty("This trial has no samples yet",
      "Record it on the live page (the exoskeleton streams its samples there), or import a trial "
      + "file from the subject's page.",
      h("a", { class: "button", href: "#/live" }, "Open the live page"),
      h("a", { class: "button", href: `#/subjects/${subject.id}` }, "Subject page")));
    replace(where, "Disagreements: none (no samples).");
    prevBtn.disabled = nextBtn.disabled = wholeBtn.disabled = true;
    page.labels.addForm.hidden = true; // nothing to place a label on yet
    page.labels.render();
  }

  // --- the plot ---------------------------------------------------------------------------
  async function draw() {
    if (!state.figure) return;
    plotEl.hidden = false;
    await drawFigure(plotEl, composeFigure(state, state.origin === null ? [] : active(), trialId), { scrollZoom: false, doubleClick: "autosize" });
    plotEl.dataset.window = state.view ? state.view.map((t) => t.toFixed(2)).join(",") : "all";
    if (!state.listening) {
      state.listening = true;
      plotEl.on("plotly_relayout", onRelayout);
      plotEl.on("plotly_click", onClick);
    }
  }

  function onClick(event) {
    const point = event && event.points && event.points[0];
    if (!point || !point.data || point.data.type !== "scatter") return; // a bar's x is its length
    if (point.data.name === MARKS_NAME && point.customdata !== undefined) {
      page.labels.select(Number(point.customdata), { reveal: false });
      return;
    }
    if (typeof point.x === "number") setCursor(point.x);
  }

  function setCursor(t) {
    state.cursor = Math.max(0, state.duration !== null ? Math.min(t, state.duration) : t);
    page.labels.addTime.value = state.cursor.toFixed(2);
    draw();
  }

  function onRelayout(event) {
    const dragged = draggedShape(event);
    if (dragged) {
      const id = state.shapeLabels[dragged.k - state.firstLabelShape];
      if (id !== undefined) page.labels.moveLabelTo(id, Number(dragged.x));
      return;
    }
    const range = rangeOf(event);
    if (range === null) return;
    clearTimeout(state.timers.zoom);
    state.timers.zoom = setTimeout(() => {
      if (range === "all") showWindow(null, { keepCurrent: true });
      else showWindow(range, { keepCurrent: true });
    }, ZOOM_FETCH_MS);
  }

  function showWindow(range, { keepCurrent = false } = {}) {
    if (!keepCurrent) state.current = range ? state.current : -1;
    if (range) {
      let [t0, t1] = range;
      if (state.duration !== null) { t0 = Math.max(0, t0); t1 = Math.min(state.duration, t1); }
      if (!(t1 > t0) || (state.duration !== null && t0 <= 0 && t1 >= state.duration)) range = null;
      else range = [t0, t1];
    }
    if (!range && !state.view && keepCurrent) return; // already the whole trial
    return load(range);
  }

  // --- disagreements ----------------------------------------------------------------------
  function jump(direction) {
    const list = state.disagreements;
    if (!list.length) { updateWhere(); return; }
    let next = state.current + direction;
    if (state.current < 0) {
      const ref = state.view ? (state.view[0] + state.view[1]) / 2 : (direction > 0 ? -Infinity : Infinity);
      next = direction > 0 ? list.findIndex((d) => d.t0 > ref) : list.findLastIndex((d) => d.t1 < ref);
    }
    if (next < 0 || next >= list.length) {
      replace(where, direction > 0 ? "No later disagreement in this trial." : "No earlier disagreement in this trial.");
      return;
    }
    state.current = next;
    const d = list[next];
    const pad = Math.max(2, (d.t1 - d.t0) * 0.5);
    showWindow([d.t0 - pad, d.t1 + pad], { keepCurrent: true });
  }

  function updateWhere() {
    const list = state.disagreements;
    if (!state.labels.some((l) => !l.deleted_at)) {
      replace(where, "Disagreements: none to show (the trial has no labels).");
    } else if (!list.length) {
      replace(where, "Labels and FSM agree over the whole trial.");
    } else if (state.current < 0) {
      replace(where, `${list.length} disagreement${list.length === 1 ? "" : "s"} of labels and FSM; press N for the next.`);
    } else {
      const d = list[state.current];
      const why = page.explain.within(d.t0, d.t1);
      replace(where, h("strong", {}, `${state.current + 1} of ${list.length}: `),
        `labels say ${modeName(d.gt)}, FSM says ${modeName(d.fsm)}, ${sec(d.t0)} – ${sec(d.t1)} `
        + `(${sec(d.t1 - d.t0)})`,
        why ? h("span", { class: "review-where-why", hook: "trial-disagreement-why" }, ` — ${why.text}`) : null);
    }
    prevBtn.disabled = nextBtn.disabled = !list.length;
  }

  return { plotEl, plotStatus, plotMessage, where, prevBtn, nextBtn, wholeBtn,
    load, draw, showWindow, jump };
}
