// The trial review's labels: the list (review/label-list.js), the editor of the selected label
// (label-editor.js: nudge, re-label, delete), the form that adds one (label-add.js), and the
// selected label's history (label-history.js). This module holds the selection and saves every
// edit at once; then the timeline and the evaluation are requested again (page.refreshAnalysis).

import * as api from "../api.js";
import { h, showError } from "../dom.js";
import { isAbort, plotTime, round6, sec } from "./common.js";
import { createAddForm } from "./label-add.js";
import { renderLabelEditor } from "./label-editor.js";
import { createHistory } from "./label-history.js";
import { renderLabelList } from "./label-list.js";

const NUDGE_SEND_MS = 450;     // a burst of nudges becomes one correction

/**
 * The labels of the review page. `page` is {ctx, main, trialId, state, controllerFor, timeline,
 * refreshAnalysis, …}; the timeline (page.timeline) is redrawn when the selection or a time changes.
 */
export function createLabels(page) {
  const { ctx, main, trialId, state } = page;
  const labelList = h("div", { class: "review-labels", hook: "trial-labels" });
  const editor = h("div", { hook: "trial-label-editor" });
  const history = createHistory(page);
  const { addTime, addForm } = createAddForm(page, { afterEdit });
  const deletedBox = h("input", { type: "checkbox", hook: "trial-include-deleted",
    onchange: async () => { state.includeDeleted = deletedBox.checked; await refresh(); } });

  const draw = () => page.timeline.draw();
  const shown = (label) => (state.origin === null ? `${label.corrected_t_s.toFixed(2)} (server time)`
    : sec(plotTime(state, label)));
  const selectedLabel = () => state.labels.find((l) => l.id === state.selectedId) || null;
  const render = () => renderLabelList(labelList, state, { shown, select });
  const renderEditor = () => renderLabelEditor(editor, state, selectedLabel(),
    { shown, nudge, relabel, deleteLabel });

  async function refresh() {
    try {
      state.labels = await api.get(`/trials/${trialId}/labels`,
        state.includeDeleted ? { include_deleted: true } : {}, { signal: ctx.signal });
    } catch (err) {
      if (!isAbort(err)) showError(err, "The labels could not be loaded");
      return;
    }
    if (state.selectedId !== null && !state.labels.some((l) => l.id === state.selectedId)) {
      state.selectedId = null;
    }
    const count = main.querySelector('[data-hook="trial-label-count"]');
    if (count) count.textContent = String(state.labels.filter((l) => !l.deleted_at).length);
    render();
    renderEditor();
  }

  async function afterEdit(labelId) {
    if (ctx.signal.aborted) return;
    await refresh();
    if (labelId !== undefined) select(labelId, { reveal: false });
    page.refreshAnalysis();
  }

  // --- the selection ----------------------------------------------------------------------
  function select(id, { reveal = false } = {}) {
    if (state.pending && state.pending.id !== id) flushNudge();
    state.selectedId = id;
    render();
    renderEditor();
    history.load();
    const label = selectedLabel();
    if (reveal && label && state.origin !== null && !label.deleted_at) {
      const x = plotTime(state, label);
      const view = state.view || [0, state.duration || x];
      if (x < view[0] || x > view[1] || !state.view) {
        page.timeline.showWindow([x - 5, x + 5], { keepCurrent: true });
        return;
      }
    }
    draw();
  }

  /** Esc: send a pending move, select nothing. */
  function deselect() {
    flushNudge();
    state.selectedId = null;
    render(); renderEditor(); history.load(); draw();
  }

  // --- edits ------------------------------------------------------------------------------
  function nudge(delta) {
    const label = selectedLabel();
    if (!label || label.deleted_at || state.origin === null) return;
    if (!state.pending || state.pending.id !== label.id) state.pending = { id: label.id, delta: 0 };
    state.pending.delta = Math.round((state.pending.delta + delta) * 1000) / 1000;
    clearTimeout(state.timers.nudge);
    state.timers.nudge = setTimeout(flushNudge, NUDGE_SEND_MS);
    render();
    renderEditor();
    draw();
  }

  async function flushNudge() {
    clearTimeout(state.timers.nudge);
    const pending = state.pending;
    state.pending = null;
    if (!pending || !pending.delta) return;
    const label = state.labels.find((l) => l.id === pending.id);
    if (!label) return;
    await saveLabel(label.id, { t_s: round6(label.pressed_t_s + pending.delta) }, "The label could not be moved");
  }

  /** On leaving the page: a move still waiting for its debounce is sent, not lost. */
  function saveOnLeave() {
    const pending = state.pending;
    const label = pending && state.labels.find((l) => l.id === pending.id);
    if (label && pending.delta) {
      api.patch(`/labels/${label.id}`, { t_s: round6(label.pressed_t_s + pending.delta) })
        .catch((err) => showError(err, "The last label move could not be saved"));
    }
  }

  function moveLabelTo(id, x) {
    const label = state.labels.find((l) => l.id === id);
    if (!label || state.origin === null) return;
    if (state.pending && state.pending.id === id) { clearTimeout(state.timers.nudge); state.pending = null; }
    state.selectedId = id;
    // corrected = raw − latency correction, so the raw press time for a corrected time x is x + correction
    const raw = state.origin + x + label.latency_correction_s;
    saveLabel(id, { t_s: round6(raw) }, "The label could not be moved");
  }

  function relabel(id, mode) {
    const label = state.labels.find((l) => l.id === id);
    if (!label || label.deleted_at || label.mode === mode) return;
    saveLabel(id, { mode }, "The label could not be changed");
  }

  async function saveLabel(id, changes, context) {
    try {
      await api.patch(`/labels/${id}`, changes, { signal: ctx.signal });
    } catch (err) {
      if (!isAbort(err)) showError(err, context);
    }
    await afterEdit(id);
  }

  async function deleteLabel(id) {
    try {
      await api.del(`/labels/${id}`, { signal: ctx.signal });
    } catch (err) {
      if (!isAbort(err)) showError(err, "The label could not be deleted");
    }
    await afterEdit(state.includeDeleted ? id : undefined);
    if (!state.includeDeleted) history.showDeleted(id);
  }

  return { labelList, editor, historyEl: history.historyEl, addTime, addForm, deletedBox,
    refresh, render, renderEditor, loadHistory: history.load, select, deselect, nudge, relabel,
    moveLabelTo, saveOnLeave };
}
