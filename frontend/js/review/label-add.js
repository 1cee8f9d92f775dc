// The trial review's form that adds a label: a time (from the trial's start; a click on the plot
// fills it in) and the mode from then on. Used by review/labels.js.

import * as api from "../api.js";
import { busy, h, showError } from "../dom.js";
import { isAbort, modeSelect, sec } from "./common.js";

function clientId() {
  const bytes = crypto.getRandomValues(new Uint8Array(8));
  return `review-${Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("")}`;
}

/** The form (`addForm`) and its time input (`addTime`); afterEdit(id) runs once a label is added. */
export function createAddForm(page, { afterEdit }) {
  const { ctx, trialId, state } = page;
  const addTime = h("input", { type: "number", step: "0.01", min: "0", hook: "trial-add-time",
    id: "trial-add-time", inputmode: "decimal" });
  const addMode = modeSelect("trial-add-mode", "walk", "Mode of the new label");
  addMode.id = "trial-add-mode";
  const addBtn = h("button", { type: "submit", class: "primary", hook: "trial-add" }, "Add label");
  const addForm = h("form", { class: "review-add", hook: "trial-add-form",
    onsubmit: (e) => { e.preventDefault(); addLabel(); } },
  h("label", { for: "trial-add-time" }, "Time (s from the trial's start)", addTime),
  h("label", { for: "trial-add-mode" }, "Mode from then on", addMode),
  addBtn);

  /** The time entered, or null (said in a banner) when there is nothing to add at it. */
  function validTime() {
    const t = Number(addTime.value);
    if (state.origin === null) { showError(new Error("This trial has no samples to label yet.")); return null; }
    if (addTime.value === "" || !Number.isFinite(t) || t < 0 || (state.duration !== null && t > state.duration)) {
      addTime.setAttribute("aria-invalid", "true");
      showError(new Error(`Give a time between 0 and ${state.duration === null ? "the end" : sec(state.duration)}.`));
      return null;
    }
    addTime.removeAttribute("aria-invalid");
    return t;
  }

  async function addLabel() {
    const t = validTime();
    if (t === null) return;
    await busy(addBtn, "Adding…", async () => {
      try {
        const label = await api.post(`/trials/${trialId}/labels`, { t_s: state.origin + t, mode: addMode.value,
          client_id: clientId(), latency_correction_s: 0 }, { signal: ctx.signal });
        await afterEdit(label.id);
      } catch (err) {
        if (!isAbort(err)) showError(err, "The label could not be added");
      }
    });
  }

  return { addTime, addForm };
}
