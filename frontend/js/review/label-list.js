// The trial review's list of labels: one row per label (time, mode, latency correction,
// source), the selected one marked and kept in view inside the list. Used by review/labels.js.

import { badge, empty, h, modeChip, replace } from "../dom.js";

const SOURCE = (label) => (label.client_id.startsWith("import-") ? "imported"
  : label.client_id.startsWith("review-") ? "review" : "live");

function labelRow(label, { selected, shown, select }) {
  return h("tr", { dataset: { labelId: String(label.id) }, class: [selected ? "selected" : "",
    label.deleted_at ? "deleted" : ""].join(" ").trim() },
  h("td", { class: "num" }, h("button", { type: "button", class: "link", hook: "trial-label-select",
    "aria-pressed": selected ? "true" : "false", onclick: () => select(label.id, { reveal: true }) },
  shown(label))),
  h("td", {}, modeChip(label.mode), label.deleted_at ? [" ", badge("deleted", "bad")] : null),
  h("td", { class: "num small muted" }, label.latency_correction_s ? `−${label.latency_correction_s.toFixed(2)} s` : "—"),
  h("td", { class: "small muted" }, SOURCE(label)));
}

function noLabels(state) {
  return empty("No labels yet",
    state.origin === null
      ? "Label this trial on the live page while it is recorded."
      : "Label this trial on the live page while it is recorded, or place labels here: click the "
        + "plot to set the cursor, choose the mode and press Add label.",
    h("a", { class: "button", href: "#/live" }, "Open the live page"));
}

/** Keep the selected row visible inside the list, without scrolling the page. */
function revealSelected(labelList, list) {
  const row = labelList.querySelector("tr.selected");
  if (!row) return;
  const top = row.offsetTop - list.tHead.offsetHeight;
  const bottom = row.offsetTop + row.offsetHeight;
  if (top < labelList.scrollTop) labelList.scrollTop = top;
  else if (bottom > labelList.scrollTop + labelList.clientHeight) {
    labelList.scrollTop = bottom - labelList.clientHeight;
  }
}

/** Draw state.labels into labelList; `shown(label)` is its time as text, `select(id, opts)` picks one. */
export function renderLabelList(labelList, state, { shown, select }) {
  if (!state.labels.length) {
    replace(labelList, noLabels(state));
    return;
  }
  // A click on a label's button re-draws the list: keep the focus on that label's button (it
  // fell to <body>, and a keyboard user lost their place).
  const active = document.activeElement;
  const focused = active && labelList.contains(active) && active.closest("tr")
    ? active.closest("tr").dataset.labelId : null;
  const rows = state.labels.map((label) => labelRow(label,
    { selected: label.id === state.selectedId, shown, select }));
  const list = h("table", { class: "data review-label-table", hook: "trial-label-table" },
    h("thead", {}, h("tr", {}, h("th", { scope: "col", class: "num" }, "Time"),
      h("th", { scope: "col" }, "Mode from then on"), h("th", { scope: "col", class: "num" }, "Latency corr."),
      h("th", { scope: "col" }, "Source"))),
    h("tbody", {}, rows));
  replace(labelList, list);
  revealSelected(labelList, list);
  if (focused) {
    const again = labelList.querySelector(`tr[data-label-id="${focused}"] [data-hook="trial-label-select"]`);
    if (again) again.focus({ preventScroll: true });
  }
}
