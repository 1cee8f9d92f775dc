// The subject page's form that starts a tuning job (clinician and above): the method, the
// threshold pair (or all three, one after another), BO iterations, the seed, and the split of
// the labelled trials into training and evaluation (the server's default, or ticked by hand).

import * as api from "../api.js";
import { PAIRS, busy, field, h } from "../dom.js";
import { ALL_PAIRS, METHODS } from "./terms.js";

const PAIR_HINTS = {
  one: "One pair per job; the other four thresholds stay as they are.",
  all: `Tunes ${PAIRS.join(", then ")}, each starting from the previous pair's result, and `
    + "proposes one set with all changes; BO iterations are per pair.",
};

/** One radio choice per method, with its explanation (BO chosen). */
function methodChoices() {
  return Object.entries(METHODS).map(([key, m]) => {
    const input = h("input", { type: "radio", name: "method", value: key, hook: `tune-method-${key}`,
      checked: key === "bo" });
    return h("label", { class: "inline choice" }, input,
      h("span", {}, h("strong", {}, m.label), h("span", { class: "muted small block" }, m.explain)));
  });
}

/** The pair chooser and its hint, which says what one pair or all of them means. */
function pairChoice() {
  const pair = h("select", { name: "pair", hook: "tune-pair" },
    PAIRS.map((p) => h("option", { value: p }, p)),
    h("option", { value: ALL_PAIRS }, "All three pairs, one after another"));
  const pairHint = h("span", { class: "muted small", hook: "tune-pair-hint", "aria-live": "polite" },
    PAIR_HINTS.one);
  pair.addEventListener("change", () => {
    pairHint.textContent = pair.value === ALL_PAIRS ? PAIR_HINTS.all : PAIR_HINTS.one;
  });
  return { pair, el: h("label", {}, "Threshold pair", pair, pairHint) };
}

/** Train / Evaluate boxes per labelled trial (the first two train), either ticked, not both. */
function trialBoxes(labelled) {
  return labelled.map((t, i) => {
    const train = h("input", { type: "checkbox", name: `train-${t.id}`, checked: i < 2,
      hook: `tune-train-${t.id}` });
    const evaluate = h("input", { type: "checkbox", name: `eval-${t.id}`, checked: i >= 2,
      hook: `tune-eval-${t.id}` });
    train.addEventListener("change", () => { if (train.checked) evaluate.checked = false; });
    evaluate.addEventListener("change", () => { if (evaluate.checked) train.checked = false; });
    return { trial: t, train, evaluate };
  });
}

function trialChooser(boxes) {
  const onTrial = (b) => h("span", { class: "visually-hidden" }, ` on ${b.trial.name || `trial ${b.trial.number}`}`);
  return h("div", { class: "trial-chooser", hook: "tune-trials", hidden: true },
    h("table", { class: "data" },
      h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "Trial"), h("th", { scope: "col" }, "Train"),
        h("th", { scope: "col" }, "Evaluate"))),
      h("tbody", {}, boxes.map((b) => h("tr", {},
        h("th", { scope: "row" }, b.trial.name || `Trial ${b.trial.number}`,
          h("span", { class: "muted small" }, ` · ${b.trial.label_count} labels`)),
        h("td", {}, h("label", { class: "inline" }, b.train, "Train", onTrial(b))),
        h("td", {}, h("label", { class: "inline" }, b.evaluate, "Evaluate", onTrial(b))))))),
    h("p", { class: "muted small" }, "A trial unticked in both columns is not used."));
}

/** The split: the server's default (as the core's split_trials does), or the trials ticked. */
function splitChoice(labelled) {
  const splitDefault = h("input", { type: "radio", name: "split", value: "default", checked: true,
    hook: "tune-split-default" });
  const splitCustom = h("input", { type: "radio", name: "split", value: "custom",
    hook: "tune-split-custom", disabled: labelled.length < 2 });
  const boxes = trialBoxes(labelled);
  const chooser = trialChooser(boxes);
  const syncSplit = () => { chooser.hidden = !splitCustom.checked; };
  splitDefault.addEventListener("change", syncSplit);
  splitCustom.addEventListener("change", syncSplit);
  const el = h("fieldset", {}, h("legend", {}, "Training and evaluation trials"),
    h("label", { class: "inline choice" }, splitDefault, h("span", {},
      h("strong", {}, "Default split"), h("span", { class: "muted small block" },
        "Train on the trials holding the subject's first two walk → other transitions of the "
        + "pair (with one per trial: the first two labelled trials); evaluate on the rest."))),
    h("label", { class: "inline choice" }, splitCustom, h("span", {},
      h("strong", {}, "Choose the trials"), h("span", { class: "muted small block" },
        labelled.length < 2 ? "Needs at least two labelled trials."
          : "Pre-set to the first two labelled trials for training, the rest for evaluation."))),
    chooser);
  return { el, splitCustom, boxes };
}

/** The job to start as the form says, or {problem, focus} when a field is not right. */
function jobBody(form, { pair, seed, iterations, split }) {
  const method = form.querySelector('input[name="method"]:checked').value;
  const body = { method, pair: pair.value, seed: Number(seed.value) };
  if (!Number.isInteger(body.seed) || body.seed < 0) {
    return { problem: "The seed must be a whole number, 0 or more.", focus: seed };
  }
  if (method === "bo") {
    body.iterations = Number(iterations.value);
    if (!Number.isInteger(body.iterations) || body.iterations < 1 || body.iterations > 500) {
      return { problem: "BO iterations must be a whole number from 1 to 500.", focus: iterations };
    }
  }
  if (split.splitCustom.checked) {
    body.train_trial_ids = split.boxes.filter((b) => b.train.checked).map((b) => b.trial.id);
    body.eval_trial_ids = split.boxes.filter((b) => b.evaluate.checked).map((b) => b.trial.id);
    if (!body.train_trial_ids.length) {
      return { problem: "Tick at least one training trial, or use the default split." };
    }
  }
  return { body };
}

/** The "Tune thresholds" panel; an observer reads why it has no form. */
export function tunePanel(ctx, trialsResult) {
  const title = h("h2", { id: "tune-title" }, "Tune thresholds");
  if (!ctx.hasRole("clinician")) {
    return h("section", { class: "panel", "aria-labelledby": "tune-title" }, title,
      h("p", { class: "muted", hook: "tune-observer-note" }, "Tuning jobs are started by a clinician. "
        + `You are logged in as ${ctx.user.role}: you can follow jobs and read their results.`));
  }
  const labelled = trialsResult.status === "fulfilled"
    ? trialsResult.value.filter((t) => t.label_count > 0) : [];
  return h("section", { class: "panel", "aria-labelledby": "tune-title" }, title,
    labelled.length ? null : h("p", { class: "muted" }, "Tuning needs labelled trials: label a "
      + "trial on its review page or during a live session first."),
    tuneForm(ctx, labelled));
}

function tuneForm(ctx, labelled) {
  const error = h("p", { class: "field-error", role: "alert", hook: "tune-error" });
  const methodInputs = methodChoices();
  const pair = pairChoice();
  const iterations = h("input", { type: "number", name: "iterations", min: 1, max: 500, value: "30",
    required: true, hook: "tune-iterations", inputmode: "numeric" });
  const seed = h("input", { type: "number", name: "seed", min: 0, value: "0", required: true,
    hook: "tune-seed", inputmode: "numeric" });
  const split = splitChoice(labelled);
  const syncMethod = () => {
    const method = methodInputs.map((l) => l.querySelector("input")).find((i) => i.checked).value;
    iterations.disabled = method !== "bo";
  };
  methodInputs.forEach((l) => l.querySelector("input").addEventListener("change", syncMethod));

  const run = h("button", { type: "submit", class: "primary", hook: "tune-run" }, "Run tuning job");
  const form = h("form", { class: "tune-form", hook: "tune-form", "aria-labelledby": "tune-title",
    novalidate: true },
    h("fieldset", {}, h("legend", {}, "Method"), methodInputs),
    h("div", { class: "row" },
      pair.el,
      field("BO iterations", iterations, "Objective evaluations (BO only); default 30."),
      field("Random seed", seed, "Same seed, same trials: same result.")),
    split.el,
    error,
    h("div", { class: "row" }, run));
  syncMethod();

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    error.textContent = "";
    const { body, problem, focus } = jobBody(form, { pair: pair.pair, seed, iterations, split });
    if (problem) {
      error.textContent = problem;
      if (focus) focus.focus();
      return;
    }
    try {
      const job = await busy(run, "Starting…", () =>
        api.post(`/subjects/${ctx.subjectId}/tuning-jobs`, body, { signal: ctx.signal }));
      ctx.navigate(`jobs/${job.id}`);
    } catch (err) {
      if (err.name !== "AbortError") error.textContent = err.message;
    }
  });
  return form;
}
