// The trial review's editor of the selected label: move it in time (±50 ms, ±500 ms), give it
// another mode, or delete it (a second press confirms). Used by review/labels.js.

import { busy, h, replace, when } from "../dom.js";
import { modeSelect, signed } from "./common.js";

export const NUDGE_S = 0.05;
export const NUDGE_BIG_S = 0.5;

/** "Delete label", which asks "Confirm: delete" first (for 4 s) and then runs onDelete. */
function deleteButton(onDelete) {
  const del = h("button", { type: "button", class: "danger", hook: "trial-label-delete" }, "Delete label");
  del.addEventListener("click", () => {
    if (del.dataset.confirm !== "yes") {
      del.dataset.confirm = "yes";
      del.textContent = "Confirm: delete";
      setTimeout(() => { if (del.isConnected) { del.dataset.confirm = ""; del.textContent = "Delete label"; } }, 4000);
      return;
    }
    busy(del, "Deleting…", onDelete);
  });
  return del;
}

function nudgeButtons(nudge) {
  const nudgeBtn = (delta, text, hookName) => h("button", { type: "button", hook: hookName,
    "aria-label": `Move the label ${delta > 0 ? "later" : "earlier"} by ${Math.abs(delta) * 1000} ms`,
    onclick: () => nudge(delta) }, text);
  return h("div", { class: "review-field" }, h("span", { id: "trial-nudge-title" }, "Move in time"),
    h("div", { class: "review-nudges", role: "group", "aria-labelledby": "trial-nudge-title" },
      nudgeBtn(-NUDGE_BIG_S, "−500 ms", "trial-nudge-back-big"), nudgeBtn(-NUDGE_S, "−50 ms", "trial-nudge-back"),
      nudgeBtn(NUDGE_S, "+50 ms", "trial-nudge-forward"), nudgeBtn(NUDGE_BIG_S, "+500 ms", "trial-nudge-forward-big")));
}

/**
 * Draw the editor of `label` (or what to do when none is selected) into `editor`; `edits` is
 * {shown(label), nudge(delta), relabel(id, mode), deleteLabel(id)}.
 */
export function renderLabelEditor(editor, state, label, { shown, nudge, relabel, deleteLabel }) {
  if (!label) {
    replace(editor, h("p", { class: "muted small", hook: "trial-no-selection" },
      "Select a label (in this list or on the plot's labels row) to move, re-label or delete it."));
    return;
  }
  if (label.deleted_at) {
    replace(editor, h("p", { class: "small" }, `Label ${label.id} was deleted ${when(label.deleted_at)}; `
      + "its history is below. Add a new label to replace it."));
    return;
  }
  const mode = modeSelect("trial-label-mode", label.mode, `Mode of label ${label.id}`);
  mode.id = "trial-label-mode";
  mode.addEventListener("change", () => relabel(label.id, mode.value));
  const del = deleteButton(() => deleteLabel(label.id));
  replace(editor, h("div", { class: "review-editor" },
    h("p", { class: "small", hook: "trial-selected" }, h("strong", {}, `Label ${label.id}`),
      ` at ${shown(label)}`, state.pending && state.pending.id === label.id
        ? h("span", { class: "muted" }, ` (moving ${signed(state.pending.delta)}…)`) : null),
    h("div", { class: "row" },
      nudgeButtons(nudge),
      h("label", { for: "trial-label-mode" }, "Mode", mode), del)));
}
