// The trial review's timeline figure as drawn: the server's figure plus the current
// disagreement, the cursor, a draggable line per label and the label markers on the labels
// row; and what a plotly relayout event says about the visible window. Used by review/timeline.js.

import { MODE_COLORS, MODES } from "../dom.js";
import { plotTime, sec } from "./common.js";

const GT_ROW = "labels (GT)";
const MAX_LABEL_LINES = 60;
export const MARKS_NAME = "labels (click to select)";

/** The shaded current disagreement and the dashed cursor, as plotly shapes. */
function overlayShapes(state) {
  const shapes = [];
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
  return shapes;
}

/** The labels that get a line: all, while few enough are in view to tell apart, else the selected. */
function linedLabels(state, labels) {
  const rel = (label) => plotTime(state, label);
  const view = state.view || [0, state.duration === null ? Infinity : state.duration];
  const inView = labels.filter((l) => rel(l) >= view[0] && rel(l) <= view[1]).length;
  return inView <= MAX_LABEL_LINES ? labels : labels.filter((l) => l.id === state.selectedId);
}

function labelLine(state, label) {
  const selected = label.id === state.selectedId;
  const x = plotTime(state, label);
  return { type: "line", name: `label ${label.id}`, xref: "x", yref: "paper", x0: x, x1: x,
    y0: 0, y1: 1, editable: true, layer: "above", opacity: selected ? 1 : 0.55,
    line: { color: selected ? "#1b2430" : MODE_COLORS[label.mode], width: selected ? 2.5 : 1 } };
}

/** The label markers on the labels row (the key letter of each mode; click to select). */
function labelMarks(state, labels) {
  const rel = (label) => plotTime(state, label);
  const selected = (l) => l.id === state.selectedId;
  return {
    type: "scatter", mode: "markers+text", name: MARKS_NAME, xaxis: "x4", yaxis: "y4",
    x: labels.map(rel), y: labels.map(() => GT_ROW), customdata: labels.map((l) => l.id),
    text: labels.map((l) => MODES[l.mode].key), textfont: { color: "#1b2430", size: 11 },
    textposition: "middle center", cliponaxis: false,
    marker: { size: labels.map((l) => (selected(l) ? 22 : 17)), color: "#ffffff",
      line: { width: labels.map((l) => (selected(l) ? 3 : 2)),
        color: labels.map((l) => (selected(l) ? "#1b2430" : MODE_COLORS[l.mode])) } },
    hovertext: labels.map((l) => `Label ${l.id}: ${MODES[l.mode].label} from ${sec(rel(l))}<br>click to select`),
    hoverinfo: "text", legendgroup: "labels", showlegend: labels.length > 0,
  };
}

/** The layout as drawn: title with the thresholds' caption, fixed height, the window in view. */
function composedLayout(state, layout, shapes, trialId) {
  const caption = layout.meta && layout.meta.threshold_set ? layout.meta.threshold_set.caption : "";
  const out = { ...layout, shapes, uirevision: `trial-${trialId}`, height: 760,
    title: { ...(layout.title || {}), text: `Labels (GT) vs FSM replay with ${caption}` },
    margin: { t: 50, r: 20, b: 50, l: 96 }, legend: { ...(layout.legend || {}), groupclick: "toggleitem" } };
  if (state.view) {
    for (const axis of ["xaxis", "xaxis2", "xaxis3", "xaxis4"]) {
      out[axis] = { ...(layout[axis] || {}), range: [...state.view], autorange: false };
    }
  }
  return out;
}

/**
 * The figure to draw from state.figure and the labels shown on it. Records in the state which
 * shape is which label's line (state.firstLabelShape, state.shapeLabels), for dragging.
 */
export function composeFigure(state, labels, trialId) {
  const { data, layout } = state.figure;
  const shapes = [...(layout.shapes || []), ...overlayShapes(state)];
  const firstLabelShape = shapes.length;
  const lines = linedLabels(state, labels);
  shapes.push(...lines.map((label) => labelLine(state, label)));
  state.firstLabelShape = firstLabelShape;
  state.shapeLabels = lines.map((l) => l.id);
  return { data: [...data, labelMarks(state, labels)], layout: composedLayout(state, layout, shapes, trialId) };
}

/** The x window a relayout event sets: [t0, t1], "all" (autorange), or null (no change of x). */
export function rangeOf(event) {
  for (const [key, value] of Object.entries(event || {})) {
    if (/^xaxis\d*\.autorange$/.test(key) && value) return "all";
    const whole = key.match(/^xaxis\d*\.range$/);
    if (whole && Array.isArray(value)) return [Number(value[0]), Number(value[1])];
    const start = key.match(/^(xaxis\d*)\.range\[0\]$/);
    if (start) return [Number(value), Number(event[`${start[1]}.range[1]`])];
  }
  return null;
}

/** The label line a relayout event dragged: {k, x} (shape index, new time) or null. */
export function draggedShape(event) {
  for (const key of Object.keys(event || {})) {
    const moved = key.match(/^shapes\[(\d+)\]\.x[01]$/);
    if (moved) { // a label line was dragged (or one of its ends)
      const k = Number(moved[1]);
      return { k, x: event[`shapes[${k}].x0`] ?? event[`shapes[${k}].x1`] };
    }
  }
  return null;
}
