// Render the server's plotly figure JSON (the server builds figures; pages only draw them).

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
