// A personalization run's convergence across steps: the best J of each pair after each step,
// per trial it trained on (J sums over every sample of every trial, so the raw best J grows
// with each trial; divided by the step's trial count it is comparable across steps). Lower is
// better; each step re-evaluates earlier points on the grown data, so a value may rise when a
// new trial makes the problem harder. Built here from the run's steps (RunOut), drawn as an
// svg plotly figure; pairs differ by marker, dash and name, not by colour alone.

import { drawFigure } from "./plot.js";

const STYLES = [
  { color: "#0072b2", symbol: "circle", dash: "solid" },
  { color: "#d55e00", symbol: "square", dash: "dash" },
  { color: "#009e73", symbol: "triangle-up", dash: "dot" },
];

const perTrial = (st, pair) => (st.best_j_per_trial ? st.best_j_per_trial[pair] : undefined);

/** The figure {data, layout} of best J per trial, per pair per step; null when no step has a J. */
export function convergenceFigure(run) {
  const steps = [...(run.steps || [])].sort((a, b) => a.number - b.number);
  const data = (run.pairs || []).map((pair, k) => {
    const style = STYLES[k % STYLES.length];
    const points = steps.filter((st) => perTrial(st, pair) !== null && perTrial(st, pair) !== undefined);
    return { type: "scatter", mode: "lines+markers", name: pair,
      x: points.map((st) => st.number), y: points.map((st) => perTrial(st, pair)),
      customdata: points.map((st) => [st.trial_ids.length, st.best_j[pair]]),
      line: { color: style.color, dash: style.dash, width: 2 },
      marker: { color: style.color, symbol: style.symbol, size: 9 },
      hovertemplate: `${pair}<br>step %{x}: best J per trial %{y:.4f}`
        + "<br>(best J %{customdata[1]:.4f} over %{customdata[0]} trials)<extra></extra>" };
  }).filter((trace) => trace.x.length);
  if (!data.length) return null;
  const last = steps.length ? steps[steps.length - 1].number : 1;
  return { data, layout: {
    height: 300, margin: { t: 16, r: 16, b: 96, l: 64 }, showlegend: true,
    legend: { orientation: "h", x: 0, y: -0.42 },
    xaxis: { title: { text: "step (one per trial whose labels are done)" }, dtick: 1,
      range: [0.5, last + 0.5], fixedrange: true, zeroline: false },
    yaxis: { title: { text: "best J per trial (lower is better)" }, fixedrange: true, rangemode: "tozero" },
  } };
}

/** Draw the run's convergence into `el` (returns false when there is nothing to draw). */
export async function drawConvergence(el, run) {
  const figure = convergenceFigure(run);
  if (!figure) return false;
  await drawFigure(el, figure, { displayModeBar: false });
  return true;
}
