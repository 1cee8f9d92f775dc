// The trial review's timeline: the server's figure (θ, θ̇, GRF, events, GT vs FSM bands) with the
// labels drawn on it, the windowed re-request after zoom/pan, and the jumps between
// disagreements of labels and FSM.

import * as api from "../api.js";
import { MODE_COLORS, MODES, empty, h, replace } from "../dom.js";
import { drawFigure, purge } from "../charts/plot.js";
import { isAbort, modeName, plotTime, sec } from "./common.js";

const ZOOM_FETCH_MS = 250;     // debounce of the windowed re-request after zoom/pan
const GT_ROW = "labels (GT)";
const MAX_LABEL_LINES = 60;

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

  const rel = (label) => plotTime(state, label);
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
      await draw();
      plotStatus.textContent = `${(meta.n_samples || 0).toLocaleString()} samples; showing `
        + `${meta.step === 1 ? "every sample" : `1 in ${meta.step} samples`} of ${sec(meta.window_s[0])} – `
        + `${sec(meta.window_s[1])}. ${meta.threshold_set ? `FSM replay with ${meta.threshold_set.caption}.` : ""}`;
      updateWhere();
      if (state.labels.length || state.origin !== null) page.labels.render();
      plotEl.dataset.loading = "false";
    } catch (err) {
      if (isAbort(err) || seq !== state.seq.timeline) return;
      plotStatus.textContent = "";
      plotEl.dataset.loading = "false";
      if (err.status === 409 && !state.figure) {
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
      } else {
        replace(plotMessage, h("p", { class: "field-error", hook: "trial-timeline-error", role: "alert" },
          `The timeline could not be drawn: ${err.message}`));
      }
    }
  }

  // --- the plot ---------------------------------------------------------------------------
  function composed() {
    const { data, layout } = state.figure;
    const base = layout.shapes || [];
    const labels = state.origin === null ? [] : active();
    const shapes = [...base];
    const disagreement = state.disagreements[state.current];
    if (disagreement) {
      shapes.push({ type: "rect", name: "current disagreement", xref: "x", yref: "paper",
        x0: disagreement.t0, x1: Math.max(disagreement.t1, disagreement.t0 + 0.02), y0: 0, y1: 1,
        fillcolor: "#D55E00", opacity: 0.12, line: { width: 0 }, layer: "below" });
    }
    if (state.cursor !== null) {
      shapes.push({ type: "line", name: "cursor", xref: "x", yref: "paper", x0: state.cursor,
        x1: state.cursor, y0: 0, y1: 1, line: { color: "#1b2430", width: 1, dash: "dash" } });
    }
    const firstLabelShape = shapes.length;
    // a line per label while they are few enough in view to tell apart (the markers stay)
    const view = state.view || [0, state.duration === null ? Infinity : state.duration];
    const inView = labels.filter((l) => rel(l) >= view[0] && rel(l) <= view[1]).length;
    const lines = inView <= MAX_LABEL_LINES ? labels
      : labels.filter((l) => l.id === state.selectedId);
    for (const label of lines) {
      const selected = label.id === state.selectedId;
      const x = rel(label);
      shapes.push({ type: "line", name: `label ${label.id}`, xref: "x", yref: "paper", x0: x, x1: x,
        y0: 0, y1: 1, editable: true, layer: "above", opacity: selected ? 1 : 0.55,
        line: { color: selected ? "#1b2430" : MODE_COLORS[label.mode], width: selected ? 2.5 : 1 } });
    }
    state.firstLabelShape = firstLabelShape;
    state.shapeLabels = lines.map((l) => l.id);
    const marks = {
      type: "scatter", mode: "markers+text", name: "labels (click to select)", xaxis: "x4", yaxis: "y4",
      x: labels.map(rel), y: labels.map(() => GT_ROW), customdata: labels.map((l) => l.id),
      text: labels.map((l) => MODES[l.mode].key), textfont: { color: "#1b2430", size: 11 },
      textposition: "middle center", cliponaxis: false,
      marker: { size: labels.map((l) => (l.id === state.selectedId ? 22 : 17)), color: "#ffffff",
        line: { width: labels.map((l) => (l.id === state.selectedId ? 3 : 2)),
          color: labels.map((l) => (l.id === state.selectedId ? "#1b2430" : MODE_COLORS[l.mode])) } },
      hovertext: labels.map((l) => `Label ${l.id}: ${MODES[l.mode].label} from ${sec(rel(l))}<br>click to select`),
      hoverinfo: "text", legendgroup: "labels", showlegend: labels.length > 0,
    };
    const caption = layout.meta && layout.meta.threshold_set ? layout.meta.threshold_set.caption : "";
    const out = { ...layout, shapes, uirevision: `trial-${trialId}`, height: 760,
      title: { ...(layout.title || {}), text: `Labels (GT) vs FSM replay with ${caption}` },
      margin: { t: 50, r: 20, b: 50, l: 70 }, legend: { ...(layout.legend || {}), groupclick: "toggleitem" } };
    if (state.view) {
      for (const axis of ["xaxis", "xaxis2", "xaxis3", "xaxis4"]) {
        out[axis] = { ...(layout[axis] || {}), range: [...state.view], autorange: false };
      }
    }
    return { data: [...data, marks], layout: out };
  }

  async function draw() {
    if (!state.figure) return;
    plotEl.hidden = false;
    await drawFigure(plotEl, composed(), { scrollZoom: false, doubleClick: "autosize" });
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
    if (point.data.name === "labels (click to select)" && point.customdata !== undefined) {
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
    for (const key of Object.keys(event || {})) {
      const moved = key.match(/^shapes\[(\d+)\]\.x[01]$/);
      if (moved) { // a label line was dragged (or one of its ends)
        const k = Number(moved[1]);
        const id = state.shapeLabels[k - state.firstLabelShape];
        const x = event[`shapes[${k}].x0`] ?? event[`shapes[${k}].x1`];
        if (id !== undefined) page.labels.moveLabelTo(id, Number(x));
        return;
      }
    }
    const range = rangeOf(event);
    if (range === null) return;
    clearTimeout(state.timers.zoom);
    state.timers.zoom = setTimeout(() => {
      if (range === "all") showWindow(null, { keepCurrent: true });
      else showWindow(range, { keepCurrent: true });
    }, ZOOM_FETCH_MS);
  }

  function rangeOf(event) {
    for (const [key, value] of Object.entries(event || {})) {
      if (/^xaxis\d*\.autorange$/.test(key) && value) return "all";
      const whole = key.match(/^xaxis\d*\.range$/);
      if (whole && Array.isArray(value)) return [Number(value[0]), Number(value[1])];
      const start = key.match(/^(xaxis\d*)\.range\[0\]$/);
      if (start) return [Number(value), Number(event[`${start[1]}.range[1]`])];
    }
    return null;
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
      replace(where, h("strong", {}, `${state.current + 1} of ${list.length}: `),
        `labels say ${modeName(d.gt)}, FSM says ${modeName(d.fsm)}, ${sec(d.t0)} – ${sec(d.t1)} `
        + `(${sec(d.t1 - d.t0)})`);
    }
    prevBtn.disabled = nextBtn.disabled = !list.length;
  }

  return { plotEl, plotStatus, plotMessage, where, prevBtn, nextBtn, wholeBtn,
    load, draw, showWindow, jump };
}
