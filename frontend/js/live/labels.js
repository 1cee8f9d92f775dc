// Labelling on the live page: four large mode buttons (keys W S A D, or this browser's choice:
// js/live/keys.js), the observer's reaction latency (js/live/latency.js), and the trial's label
// list with undo (Backspace / Ctrl+Z), edit and delete. Each
// press is stamped in server time (the clock offset the status strip measured) with the
// reaction latency as correction, and kept in the outbox (outbox.js) until the server has it.

import { MODES, badge, h, modeChip, replace } from "../dom.js";
import * as outbox from "../outbox.js";
import { recording, secs } from "./common.js";
import { keyList, readKeys } from "./keys.js";
import { createLatencyForm } from "./latency.js";

const NUDGE_S = 0.1;
const STATE_BADGE = { saved: ["saved", "ok"], pending: ["waiting to be sent", "warn"],
  sending: ["sending…", "neutral"], saving: ["saving change…", "warn"], failed: ["refused", "bad"] };

const typing = (el) => el && (el.isContentEditable || ["INPUT", "SELECT", "TEXTAREA"].includes(el.tagName));

/** A large mode button; a press counts from when the finger or pointer went down. */
function modeButton(mode, meta, press) {
  const button = h("button", { type: "button", class: `live-mode live-mode-${mode}`,
    hook: `live-mode-${mode}`, disabled: true, dataset: { mode } },
  h("kbd", {}, meta.key), h("span", { class: `mode mode-${mode}` }, meta.label),
  h("span", { class: "live-mode-next-tag", hook: "live-mode-next", hidden: true }, "next"));
  let downAt = null;
  button.addEventListener("pointerdown", (event) => { downAt = event.timeStamp; });
  button.addEventListener("click", (event) => {
    const at = downAt !== null && event.timeStamp - downAt < 1500 ? downAt : event.timeStamp;
    downAt = null;
    press(mode, at);
  });
  return button;
}

/** Backspace, or Ctrl/Cmd+Z, undoes the last label. */
function isUndoKey(event, key) {
  return (key === "backspace" && !event.ctrlKey && !event.metaKey && !event.altKey)
    || (key === "z" && (event.ctrlKey || event.metaKey) && !event.shiftKey && !event.altKey);
}

/** The "Status" cell: saved / waiting / refused, why, and Discard for a refused one. */
function stateCell(r, lastTry, discard) {
  const [text, kind] = STATE_BADGE[r.state];
  return h("td", { hook: "live-label-state" }, badge(text, kind),
    r.error ? h("span", { class: "field-error" }, ` ${r.error} `) : null,
    r.state === "pending" && lastTry ? h("span", { class: "small muted live-label-why" },
      ` Last try: ${lastTry}`) : null,
    r.state === "failed" ? h("button", { type: "button", hook: "live-label-discard",
      onclick: () => discard(r) }, "Discard") : null);
}

/** The "Change" cell: another mode, 0.1 s earlier or later, delete. */
function changeCell(r, rel, { edit, removeRow, keys }) {
  const select = h("select", { hook: "live-label-mode-edit", "aria-label": `Mode of the label at ${rel(r.corrected_t_s)}` },
    Object.entries(MODES).map(([m, meta]) => h("option", { value: m, selected: m === r.mode },
      `${keys[m].toUpperCase()} · ${meta.label}`)));
  select.addEventListener("change", () => edit(r, { mode: select.value }));
  return h("td", { class: "live-label-actions" }, select,
    h("button", { type: "button", hook: "live-label-earlier", "aria-label": `0.1 s earlier`,
      onclick: () => edit(r, { t_s: r.pressed_t_s - NUDGE_S }) }, "−0.1 s"),
    h("button", { type: "button", hook: "live-label-later", "aria-label": `0.1 s later`,
      onclick: () => edit(r, { t_s: r.pressed_t_s + NUDGE_S }) }, "+0.1 s"),
    h("button", { type: "button", hook: "live-label-delete", onclick: () => removeRow(r) }, "Delete"));
}

/** The label list, newest first; `actions` is {rel(t), lastTry, edit, removeRow, discard}. */
function labelTable(rows, { rel, lastTry, ...actions }) {
  return h("table", { class: "data live-label-table" },
    h("caption", { class: "small muted" }, "Newest first. Time = press time minus the reaction "
      + "latency, in seconds since the trial started."),
    h("thead", {}, h("tr", {}, ["Mode", "Time", "Pressed", "Correction", "Status", "Change"].map((c) =>
      h("th", { scope: "col", class: ["Time", "Pressed", "Correction"].includes(c) ? "num" : null }, c)))),
    h("tbody", {}, rows.map((r, i) => h("tr", { dataset: { hook: "live-label", clientId: r.client_id,
      labelId: r.id ?? "", mode: r.mode, state: r.state, rawTS: String(r.pressed_t_s),
      correctedTS: String(r.corrected_t_s), latencyCorrectionS: String(r.latency_correction_s),
      index: String(rows.length - i) } },
    h("td", { hook: "live-label-mode" }, modeChip(r.mode)),
    h("td", { class: "num", hook: "live-label-corrected" }, rel(r.corrected_t_s)),
    h("td", { class: "num", hook: "live-label-raw" }, rel(r.pressed_t_s)),
    h("td", { class: "num", hook: "live-label-correction" }, `−${secs(r.latency_correction_s)}`),
    stateCell(r, lastTry, actions.discard),
    changeCell(r, rel, actions)))));
}

/** After a redraw: focus the control (by hook) of the row (by client id) that had it. */
function refocus(labelList, [hookName, clientId]) {
  const row = labelList.querySelector(`[data-client-id="${clientId}"]`);
  const target = row && row.querySelector(`[data-hook="${hookName}"]`);
  if (target) target.focus();
}

/**
 * The "subject is now…" panel (`act`) and the label list panel (`list`) on the page state `s`;
 * render() redraws the list (and the plot's label lines), setRecording(rec) enables the
 * buttons. Listens to the keyboard and the outbox until destroy().
 */
export function createLabels(s, { signal, plot, status, say, setUser, aids }) {
  let keys = readKeys();
  const modeButtons = Object.entries(MODES).map(([mode, meta]) => modeButton(mode, meta, press));
  const latencyForm = createLatencyForm(s, { signal, say, setUser });
  const modesHint = h("p", { class: "small muted", hook: "live-modes-hint" });
  const undoButton = h("button", { type: "button", hook: "live-undo", onclick: () => undo() },
    "Undo last label (Backspace)");
  const labelList = h("div", { class: "live-labels", hook: "live-labels" });

  const act = h("section", { class: "panel live-act", "aria-label": "Label the subject's mode" },
    h("div", { class: "row live-act-head" }, h("h2", {}, "The subject is now…"), aids.timer),
    aids.el,
    h("div", { class: "live-modes", hook: "live-modes" }, modeButtons),
    modesHint,
    aids.settings,
    latencyForm);
  const list = h("section", { class: "panel", "aria-label": "Labels of this trial" },
    h("div", { class: "row live-labels-head" }, h("h2", {}, "Labels of this trial"),
      h("span", { class: "grow" }), undoButton),
    labelList);

  function press(mode, eventTimeStamp) {
    if (!recording(s)) {
      say("Start a trial first: labels belong to a trial.");
      return;
    }
    // the event's own time (when the key or finger went down), on the Date.now() clock
    const browserMs = eventTimeStamp !== undefined
      ? Date.now() - (performance.now() - eventTimeStamp) : Date.now();
    const tS = browserMs / 1000 + (s.clock ? s.clock.offset_s : 0);
    const entry = outbox.addLabel({ trialId: s.trial.id, mode, tS, latencyCorrectionS: s.latencyS });
    const button = modeButtons.find((b) => b.dataset.mode === mode);
    button.classList.add("pressed");
    setTimeout(() => button.classList.remove("pressed"), 250);
    say(`${MODES[mode].label} at ${secs(tS - s.latencyS - Date.parse(s.trial.started_at) / 1000, 1)}.`);
    renderLabels();
    return entry;
  }

  const visibleLabels = () => (s.trial ? outbox.labelRows(s.trial.id, s.serverLabels) : []);

  function renderLabels() {
    renderList();
    aids.render();
  }

  function renderList() {
    status.renderOutbox();
    const rows = visibleLabels();
    plot.setLabels(rows.map((r) => ({ t_s: r.corrected_t_s, mode: r.mode, pending: r.state !== "saved" })));
    undoButton.disabled = rows.length === 0;
    const focused = document.activeElement && labelList.contains(document.activeElement)
      ? [document.activeElement.dataset.hook, document.activeElement.closest("[data-client-id]")?.dataset.clientId]
      : null;
    if (!s.trial) {
      replace(labelList, h("p", { class: "muted" }, "Labels appear here as you press the mode buttons."));
      return;
    }
    if (!rows.length) {
      replace(labelList, h("p", { class: "muted", hook: "live-labels-empty" },
        `No labels yet: press ${keyList(keys).replaceAll(" ", ", ").replace(/, (\S+)$/, " or $1")} `
        + "(or the buttons) when the subject's mode changes."));
      return;
    }
    const startS = Date.parse(s.trial.started_at) / 1000;
    const rel = (t) => secs(t - startS);
    const lastTry = outbox.status().lastError;
    replace(labelList, labelTable(rows, { rel, lastTry, edit, removeRow, keys,
      discard: (r) => { outbox.discard(r.client_id); renderLabels(); } }));
    if (focused) refocus(labelList, focused);
  }

  function asLabel(r) {
    return r.label || { client_id: r.client_id, id: r.id, mode: r.mode, pressed_t_s: r.pressed_t_s,
      latency_correction_s: r.latency_correction_s };
  }

  function edit(r, changes) {
    outbox.editLabel(asLabel(r), s.trial.id, changes);
    say(changes.mode ? `Label changed to ${MODES[changes.mode].label}.` : "Label time moved.");
    renderLabels();
  }

  function removeRow(r) {
    const outcome = outbox.removeLabel(asLabel(r), s.trial.id);
    if (outcome === "dropped") s.serverLabels.delete(r.client_id);
    say(`${MODES[r.mode].label} label at ${secs(r.corrected_t_s - Date.parse(s.trial.started_at) / 1000, 1)} removed.`);
    renderLabels();
  }

  function undo() {
    const rows = visibleLabels();
    if (!rows.length) { say("Nothing to undo."); return; }
    const last = rows.reduce((a, b) => (b.pressed_t_s > a.pressed_t_s ? b : a));
    removeRow(last);
  }


  function onKey(event) {
    if (event.defaultPrevented || typing(event.target) || typing(document.activeElement)) return;
    if (document.querySelector("dialog[open]")) return;
    const key = event.key.toLowerCase();
    if (isUndoKey(event, key)) {
      event.preventDefault();
      if (!event.repeat && s.trial) undo();
      return;
    }
    if (event.ctrlKey || event.metaKey || event.altKey) return;
    const mode = Object.keys(keys).find((m) => keys[m] === key);
    if (!mode) return;
    event.preventDefault();
    if (!event.repeat) press(mode, event.timeStamp);
  }
  document.addEventListener("keydown", onKey);

  const unsubscribe = outbox.subscribe((event) => {
    if (event.type === "acked" && s.trial && event.label && event.label.trial_id === s.trial.id) {
      s.serverLabels.set(event.label.client_id, event.label);
    } else if (event.type === "removed") {
      s.serverLabels.delete(event.entry.client_id);
    }
    renderLabels();
  });

  let recordingNow = false;
  function renderKeys() {
    for (const b of modeButtons) {
      const key = keys[b.dataset.mode].toUpperCase();
      b.querySelector("kbd").textContent = key;
      b.setAttribute("aria-keyshortcuts", key);
    }
    modesHint.textContent = recordingNow
      ? `Press when the subject's mode changes (keys ${keyList(keys)}; Backspace or Ctrl+Z undoes the last).`
      : "Start a trial to label: labels belong to a trial (the list below stays editable).";
  }
  renderKeys();

  return {
    act, list, render: renderLabels,
    /** Enable the mode buttons while a trial records, and say so. */
    setRecording(rec) {
      recordingNow = Boolean(rec);
      for (const b of modeButtons) b.disabled = !rec;
      renderKeys();
      aids.render();
    },
    /** The mode keys in use ({mode: lower-case key}); setKeys(keys) changes them. */
    keys: () => keys,
    setKeys(next) {
      keys = next;
      renderKeys();
      renderLabels();
      say(`Keys saved: ${keyList(keys)}.`);
    },
    /** The trial's labels shown (the outbox's and the server's), in no particular order. */
    rows: visibleLabels,
    /** Mark the button of `mode` as the one expected next (null: none). */
    markNext(mode) {
      for (const b of modeButtons) {
        const next = b.dataset.mode === mode;
        b.classList.toggle("live-mode-expected", next);
        b.querySelector('[data-hook="live-mode-next"]').hidden = !next;
      }
    },
    destroy() {
      document.removeEventListener("keydown", onKey);
      unsubscribe();
    },
  };
}
