// The trial review's history of the selected label: who did what when, and each change in
// words (mode, time, latency correction). Used by review/labels.js.

import * as api from "../api.js";
import { MODES, h, replace, when } from "../dom.js";
import { isAbort, sec, signed } from "./common.js";

/** One history entry's change in words ("mode Walk → Sit; time 1.20 s → 1.25 s (+0.05 s)"). */
function change(state, entry) {
  const at = (v) => (state.origin === null ? `${v.t_s.toFixed(2)}` : sec(v.t_s - state.origin));
  const { before, after } = entry;
  if (!before) return `${MODES[after.mode] ? MODES[after.mode].label : after.mode} from ${at(after)}`;
  if (entry.action === "deleted") return `${MODES[before.mode].label} at ${at(before)} deleted`;
  const parts = [];
  if (before.mode !== after.mode) parts.push(`mode ${MODES[before.mode].label} → ${MODES[after.mode].label}`);
  if (before.t_s !== after.t_s) parts.push(`time ${at(before)} → ${at(after)} (${signed(after.t_s - before.t_s)})`);
  if (before.latency_correction_s !== after.latency_correction_s) {
    parts.push(`latency correction ${before.latency_correction_s} → ${after.latency_correction_s} s`);
  }
  return parts.join("; ") || "no visible change";
}

function historyList(state, entries) {
  return h("ol", { class: "review-history", hook: "trial-history-list" },
    entries.slice().reverse().map((e) => h("li", { hook: "trial-history-entry" },
      h("div", {}, h("strong", {}, e.action), " by ", e.actor_email || "an unknown user",
        h("span", { class: "muted small" }, ` · ${when(e.at)}`)),
      h("div", { class: "small" }, change(state, e)))));
}

/** The history panel (`historyEl`); load() shows the selected label's, newest first. */
export function createHistory(page) {
  const { state } = page;
  const historyEl = h("div", { hook: "trial-history" });

  async function load() {
    const id = state.selectedId;
    const seq = ++state.seq.history;
    if (id === null) {
      replace(historyEl, h("p", { class: "small muted" }, "No label selected."));
      return;
    }
    try {
      const entries = await api.get(`/labels/${id}/history`, {}, { signal: page.controllerFor("history") });
      if (seq !== state.seq.history) return;
      replace(historyEl, historyList(state, entries));
    } catch (err) {
      if (isAbort(err) || seq !== state.seq.history) return;
      replace(historyEl, h("p", { class: "field-error" }, `The history could not be loaded: ${err.message}`));
    }
  }

  /** A label just deleted (and deleted labels hidden): say where its history went. */
  function showDeleted(id) {
    replace(historyEl, h("p", { class: "small muted" },
      `Label ${id} was deleted; tick "Show deleted labels" to see its history.`));
  }

  return { historyEl, load, showDeleted };
}
