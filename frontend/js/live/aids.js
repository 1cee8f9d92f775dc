// Labelling aids beside the mode buttons of the live page, where the observer looks: the trial
// timer (seconds since the trial started: the label list's time base), the protocol's next
// expected mode as a prompt (its button marked "next" in words, not colour alone), a warning
// when the device's data stops while the trial records, and the choice of the mode keys
// (js/live/keys.js). The protocol and the keys are this browser's choice, kept in it.

import { MODES, field, h, replace } from "../dom.js";
import { STALL_S, dataGapS, mmss, recording, trialElapsedS } from "./common.js";
import { DEFAULT_KEYS, keysProblem, readKeys, writeKeys } from "./keys.js";

const PROTOCOL_KEY = "exotune.live.protocol.v1";
const TICK_MS = 100;

/**
 * The trial protocols an observer may follow. "paper" is the trial of the paper (section III)
 * and of the simulator (core/sim/protocol.py): walk, sit, walk, climb, walk, descend, walk —
 * each of the six transitions once.
 */
export const PROTOCOLS = {
  paper: { label: "W → S → W → SA → W → SD → W",
    modes: ["walk", "sit", "walk", "stair_ascent", "walk", "stair_descent", "walk"] },
  free: { label: "None: no prompt", modes: null },
};

/**
 * Where the labels (modes in time order) are in the protocol's `modes`:
 * {state: "next", mode, step, of} — the mode expected next, the step it is (1-based) of how
 * many; {state: "done"} — every step labelled; {state: "off", index, got, expected} — the
 * index-th label (0-based) is not the protocol's next mode. A repeat of the mode the subject
 * is in (a second press) stays on the protocol.
 */
export function protocolStep(modes, labelModes) {
  let at = -1; // the step of the last label
  for (const [index, mode] of labelModes.entries()) {
    if (at >= 0 && mode === modes[at]) continue;
    if (mode === modes[at + 1]) { at += 1; continue; }
    return { state: "off", index, got: mode, expected: modes[at + 1] ?? null };
  }
  if (at === modes.length - 1) return { state: "done" };
  return { state: "next", mode: modes[at + 1], step: at + 2, of: modes.length };
}

function readProtocol() {
  try {
    const kept = window.localStorage.getItem(PROTOCOL_KEY);
    return Object.hasOwn(PROTOCOLS, kept) ? kept : "paper"; // own names only: not "toString"
  } catch { return "paper"; }
}

function keepProtocol(name) {
  try { window.localStorage.setItem(PROTOCOL_KEY, name); } catch { /* held until the page is left */ }
}

/** 1 → "1st", 2 → "2nd", 11 → "11th", 23 → "23rd". */
function ordinal(n) {
  const suffix = n % 100 >= 11 && n % 100 <= 13 ? "th" : { 1: "st", 2: "nd", 3: "rd" }[n % 10] || "th";
  return `${n}${suffix}`;
}

/** The keys form: one input per mode, Save, Defaults; `onKeys(keys)` gets the saved keys. */
function keysForm(keys, onKeys) {
  const inputs = Object.fromEntries(Object.entries(MODES).map(([mode, meta]) => [mode,
    h("input", { type: "text", hook: `live-key-${mode}`, maxlength: "1", size: "2",
      autocomplete: "off", spellcheck: "false", value: keys[mode].toUpperCase(),
      "aria-label": `Key for ${meta.label}` })]));
  const error = h("span", { class: "field-error", hook: "live-keys-error", role: "alert" });
  const form = h("form", { class: "live-keys", hook: "live-keys-form", "aria-label": "Mode keys" },
    h("div", { class: "live-keys-fields" }, Object.entries(MODES).map(([mode, meta]) =>
      field(meta.label, inputs[mode]))),
    h("div", { class: "row" },
      h("button", { type: "submit", hook: "live-keys-save" }, "Save keys"),
      h("button", { type: "button", hook: "live-keys-default", onclick: () => save(DEFAULT_KEYS) },
        "Back to W S A D")),
    error);

  function save(chosen) {
    const problem = keysProblem(chosen);
    for (const input of Object.values(inputs)) input.removeAttribute("aria-invalid");
    if (problem) {
      error.textContent = problem;
      for (const input of Object.values(inputs)) input.setAttribute("aria-invalid", "true");
      return;
    }
    const next = Object.fromEntries(Object.keys(MODES).map((m) => [m, chosen[m].trim().toLowerCase()]));
    for (const [mode, input] of Object.entries(inputs)) input.value = next[mode].toUpperCase();
    error.textContent = "";
    writeKeys(next);
    onKeys(next);
  }
  form.addEventListener("submit", (event) => {
    event.preventDefault();
    save(Object.fromEntries(Object.entries(inputs).map(([m, input]) => [m, input.value])));
  });
  return form;
}

/**
 * The aids on the page state `s`: `timer` (beside the panel's heading), `el` (the no-data alert
 * and the prompt, above the mode buttons), `settings` (protocol and keys, folded, below them).
 * `labelsOf()` is the label panel (js/live/labels.js: its rows, keys and "next" mark) once made;
 * render() follows a new trial or label; destroy() stops the timer.
 */
export function createAids(s, { labelsOf, deviceSerial }) {
  let protocol = readProtocol();
  const timer = h("span", { class: "live-timer-value", hook: "live-timer" }, "–:––.–");
  const protocolSelect = h("select", { hook: "live-protocol" },
    Object.entries(PROTOCOLS).map(([name, p]) => h("option", { value: name, selected: name === protocol }, p.label)));
  protocolSelect.addEventListener("change", () => {
    protocol = protocolSelect.value;
    keepProtocol(protocol);
    render();
  });
  const prompt = h("p", { class: "live-next", hook: "live-next", "aria-live": "polite" });
  const stopped = h("p", { class: "banner error live-data-stopped", hook: "live-data-stopped",
    role: "alert", hidden: true });
  const el = h("div", { class: "live-aids" }, stopped, prompt);
  const timerEl = h("div", { class: "live-timer", role: "timer", "aria-label": "Trial time" },
    h("span", { class: "live-stat-name" }, "Trial time"), timer);
  const settings = h("details", { class: "live-settings", hook: "live-keys" },
    h("summary", {}, "Protocol and keys"),
    field("Protocol", protocolSelect, "The paper's trial: each transition once. The prompt follows it."),
    keysForm(readKeys(), (keys) => labelsOf().setKeys(keys)));

  function renderTimer() {
    timer.textContent = s.trial ? mmss(trialElapsedS(s), true) : "–:––.–";
    timer.dataset.state = recording(s) ? "recording" : (s.trial ? s.trial.status : "none");
  }

  /** The trial records, its socket said hello, and no chunk came for STALL_S or more. */
  function renderStall() {
    const gap = recording(s) ? dataGapS(s) : 0;
    const stall = gap >= STALL_S;
    if (stall) {
      const what = s.lastChunkAt ? `No data from ${deviceSerial()} for ${Math.floor(gap)} s`
        : `No data from ${deviceSerial()} yet (${Math.floor(gap)} s)`;
      stopped.textContent = `${what}: is it on and streaming? Labels you press are still kept.`;
    }
    if (stopped.hidden === stall) stopped.hidden = !stall;
    stopped.dataset.gapS = stall ? String(Math.floor(gap)) : "";
  }

  function render() {
    const labels = labelsOf();
    if (!labels) return;
    renderTimer();
    renderStall();
    const modes = PROTOCOLS[protocol].modes;
    prompt.hidden = !modes;
    if (!modes || !s.trial) {
      labels.markNext(null);
      replace(prompt, modes ? "Start a trial: the prompt follows its labels." : "");
      prompt.dataset.state = modes ? "idle" : "free";
      return;
    }
    const rows = labels.rows().slice().sort((a, b) => a.corrected_t_s - b.corrected_t_s);
    const step = protocolStep(modes, rows.map((r) => r.mode));
    prompt.dataset.state = step.state;
    prompt.dataset.mode = step.mode || "";
    labels.markNext(step.state === "next" && recording(s) ? step.mode : null);
    const keys = labels.keys();
    if (step.state === "next") {
      replace(prompt, `Next (step ${step.step} of ${step.of}): `,
        h("kbd", {}, keys[step.mode].toUpperCase()), ` ${MODES[step.mode].label}`);
    } else if (step.state === "done") {
      replace(prompt, "Every step of the protocol is labelled: stop the trial when the subject stands.");
    } else {
      const expected = step.expected ? MODES[step.expected].label : "nothing more";
      replace(prompt, `Off the protocol: the ${ordinal(step.index + 1)} label is ${MODES[step.got].label}, `
        + `where it expects ${expected}. Correct the label, or choose the protocol None.`);
    }
  }

  const tick = setInterval(() => { renderTimer(); renderStall(); }, TICK_MS);
  return { timer: timerEl, el, settings, render, destroy() { clearInterval(tick); } };
}
