// The form that starts a personalization run on the live page (clinician): which pairs (all
// three by default), the method (BO by default), the budget per pair, the new evaluations per
// step, and how long a stopped trial stays without label changes before its labels count as done.
// POST /sessions/{id}/personalization-runs; js/live/run.js shows the run it started.

import * as api from "../api.js";
import { PAIRS, busy, field, h } from "../dom.js";
import { RUN_DEFAULTS } from "../runs/terms.js";
import { METHODS } from "../tuning/terms.js";

const number = (hookName, value, { min, max, step = 1 }) => h("input", { type: "number", hook: hookName,
  value: String(value), min: String(min), max: String(max), step: String(step), required: true,
  inputmode: step === 1 ? "numeric" : "decimal" });

/** The start form for session `sessionId`; `onStarted(run)` gets the server's RunOut. */
export function runForm(sessionId, { signal, onStarted }) {
  const pairBoxes = PAIRS.map((pair) => h("input", { type: "checkbox", checked: true, value: pair,
    hook: "live-run-pair", dataset: { pair } }));
  const method = h("select", { hook: "live-run-method", name: "method" },
    Object.entries(METHODS).map(([key, m]) => h("option", { value: key, selected: key === RUN_DEFAULTS.method },
      m.label)));
  // the server's limits (schemas/personalization.RunCreate)
  const budget = number("live-run-budget", RUN_DEFAULTS.budget_per_pair, { min: 2, max: 500 });
  const stepIterations = number("live-run-step-iterations", RUN_DEFAULTS.step_iterations, { min: 2, max: 500 });
  const quiet = number("live-run-quiet", RUN_DEFAULTS.quiet_s, { min: 0.1, max: 3600, step: 0.1 });
  const error = h("p", { class: "field-error", role: "alert", hook: "live-run-error" });
  const submit = h("button", { type: "submit", class: "primary", hook: "live-run-start" }, "Start the run");
  const form = h("form", { class: "live-run-form", hook: "live-run-form", novalidate: true },
    h("p", { class: "small muted" }, "Each time a trial is stopped and its labels are done, the "
      + "server tunes again over every labelled trial of the subject so far, and evaluates the "
      + "newest candidate in shadow on the next trials while the device keeps its approved set."),
    h("fieldset", {}, h("legend", {}, "Pairs to tune"),
      pairBoxes.map((box) => h("label", { class: "inline" }, box, box.value))),
    h("div", { class: "row" }, field("Method", method),
      field("Budget per pair", budget, "evaluations, whole run"),
      field("Evaluations per step", stepIterations, "new ones per pair"),
      field("Labels done after", quiet, "seconds stopped without a label change")),
    error,
    h("div", { class: "row" }, submit));

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    error.textContent = "";
    const pairs = pairBoxes.filter((b) => b.checked).map((b) => b.value);
    if (!pairs.length) { error.textContent = "Choose at least one pair to tune."; pairBoxes[0].focus(); return; }
    for (const input of [budget, stepIterations, quiet]) {
      if (!input.checkValidity() || input.value === "") {
        error.textContent = `${input.closest("label").firstChild.textContent}: ${input.validationMessage || "enter a number"}`;
        input.focus();
        return;
      }
    }
    const body = { pairs, method: method.value, budget_per_pair: Number(budget.value),
      step_iterations: Number(stepIterations.value), quiet_s: Number(quiet.value) };
    try {
      const run = await busy(submit, "Starting…", () => api.post(`/sessions/${sessionId}/personalization-runs`,
        body, { signal }));
      onStarted(run);
    } catch (err) {
      if (err.name !== "AbortError") error.textContent = `The run could not start: ${err.message}`;
    }
  });
  return form;
}
