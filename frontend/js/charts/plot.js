// Render the server's plotly figure JSON (the server builds figures; pages only draw them):
// draw a figure into an element, or fetch the server's figure at a path and draw it there.

import * as api from "../api.js";
import { h, replace } from "../dom.js";

const CONFIG = { responsive: true, displaylogo: false, modeBarButtonsToRemove: ["sendDataToCloud"] };

/** plotly.js, loaded by a deferred classic script from /static/vendor (never a CDN). */
export function plotly() {
  if (!window.Plotly) throw new Error("plotly.js did not load; reload the page.");
  return window.Plotly;
}

/** Draw (or redraw in place) a figure {data, layout} into el. */
export async function drawFigure(el, figure, config = {}) {
  const layout = { margin: { t: 40, r: 20, b: 45, l: 60 }, font: { family: "system-ui, sans-serif", size: 12 },
    paper_bgcolor: "#ffffff", plot_bgcolor: "#ffffff", ...(figure.layout || {}) };
  await plotly().react(el, figure.data || [], layout, { ...CONFIG, ...config });
  el.dataset.drawn = "true";
  return el;
}

/** Free a plot's resources when its view goes away. */
export function purge(el) {
  if (el && window.Plotly) window.Plotly.purge(el);
}

/**
 * Draw the server's figure at path into el; on failure show the server's sentence instead.
 * `top` makes room between the figure's title and its subplot titles; y-axis labels get the
 * left margin they need (category names such as "steady walk<br>(n=114)").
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
