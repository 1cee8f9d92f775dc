// The trial review's labels: the list, the editor of the selected label (nudge, re-label,
// delete), the form that adds one, and the selected label's history. Every edit is saved at
// once and then the timeline and the evaluation are requested again (page.refreshAnalysis).

import * as api from "../api.js";
import { MODES, badge, busy, empty, h, modeChip, replace, showError, when } from "../dom.js";
import { isAbort, modeSelect, plotTime, round6, sec, signed } from "./common.js";

export const NUDGE_S = 0.05;
export const NUDGE_BIG_S = 0.5;
const NUDGE_SEND_MS = 450;     // a burst of nudges becomes one correction

function clientId() {
  const bytes = crypto.getRandomValues(new Uint8Array(8));
  return `review-${Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("")}`;
}

/**
 * The labels of the review page. `page` is {ctx, main, trialId, state, controllerFor, timeline,
 * refreshAnalysis, …}; the timeline (page.timeline) is redrawn when the selection or a time changes.
 */
export function createLabels(page) {
  const { ctx, main, trialId, state } = page;
  const labelList = h("div", { class: "review-labels", hook: "trial-labels" });
  const editor = h("div", { hook: "trial-label-editor" });
  const historyEl = h("div", { hook: "trial-history" });
  const addTime = h("input", { type: "number", step: "0.01", min: "0", hook: "trial-add-time",
    id: "trial-add-time", inputmode: "decimal" });
  const addMode = modeSelect("trial-add-mode", "walk", "Mode of the new label");
  addMode.id = "trial-add-mode";
  const addBtn = h("button", { type: "submit", class: "primary", hook: "trial-add" }, "Add label");
  const addForm = h("form", { class: "review-add", hook: "trial-add-form",
    onsubmit: (e) => { e.preventDefault(); addLabel(); } },
  h("label", { for: "trial-add-time" }, "Time (s from the first sample)", addTime),
  h("label", { for: "trial-add-mode" }, "Mode from then on", addMode),
  addBtn);
  const deletedBox = h("input", { type: "checkbox", hook: "trial-include-deleted",
    onchange: async () => { state.includeDeleted = deletedBox.checked; await refresh(); } });

  const rel = (label) => plotTime(state, label);
  const draw = () => page.timeline.draw();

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

  // --- the list ---------------------------------------------------------------------------
  const shown = (label) => (state.origin === null ? `${label.corrected_t_s.toFixed(2)} (server time)` : sec(rel(label)));

  function render() {
    if (!state.labels.length) {
      replace(labelList, empty("No labels yet",
        state.origin === null
          ? "Label this trial on the live page while it is recorded."
          : "Label this trial on the live page while it is recorded, or place labels here: click the "
            + "plot to set the cursor, choose the mode and press Add label.",
        h("a", { class: "button", href: "#/live" }, "Open the live page")));
      return;
    }
    const rows = state.labels.map((label) => {
      const selected = label.id === state.selectedId;
      return h("tr", { dataset: { labelId: String(label.id) }, class: [selected ? "selected" : "",
        label.deleted_at ? "deleted" : ""].join(" ").trim() },
      h("td", { class: "num" }, h("button", { type: "button", class: "link", hook: "trial-label-select",
        "aria-pressed": selected ? "true" : "false", onclick: () => select(label.id, { reveal: true }) },
      shown(label))),
      h("td", {}, modeChip(label.mode), label.deleted_at ? [" ", badge("deleted", "bad")] : null),
      h("td", { class: "num small muted" }, label.latency_correction_s ? `−${label.latency_correction_s.toFixed(2)} s` : "—"),
      h("td", { class: "small muted" }, label.client_id.startsWith("import-") ? "imported" : label.client_id.startsWith("review-") ? "review" : "live"));
    });
    const list = h("table", { class: "data review-label-table", hook: "trial-label-table" },
      h("thead", {}, h("tr", {}, h("th", { scope: "col", class: "num" }, "Time"),
        h("th", { scope: "col" }, "Mode from then on"), h("th", { scope: "col", class: "num" }, "Latency corr."),
        h("th", { scope: "col" }, "Source"))),
      h("tbody", {}, rows));
    replace(labelList, list);
    const row = labelList.querySelector("tr.selected");
    if (row) { // keep the selected row visible inside the list, without scrolling the page
      const top = row.offsetTop - list.tHead.offsetHeight;
      const bottom = row.offsetTop + row.offsetHeight;
      if (top < labelList.scrollTop) labelList.scrollTop = top;
      else if (bottom > labelList.scrollTop + labelList.clientHeight) {
        labelList.scrollTop = bottom - labelList.clientHeight;
      }
    }
  }

  function selectedLabel() {
    return state.labels.find((l) => l.id === state.selectedId) || null;
  }

  function select(id, { reveal = false } = {}) {
    if (state.pending && state.pending.id !== id) flushNudge();
    state.selectedId = id;
    render();
    renderEditor();
    loadHistory();
    const label = selectedLabel();
    if (reveal && label && state.origin !== null && !label.deleted_at) {
      const x = rel(label);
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
    render(); renderEditor(); loadHistory(); draw();
  }

  // --- the editor -------------------------------------------------------------------------
  function renderEditor() {
    const label = selectedLabel();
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
    const nudgeBtn = (delta, text, hookName) => h("button", { type: "button", hook: hookName,
      "aria-label": `Move the label ${delta > 0 ? "later" : "earlier"} by ${Math.abs(delta) * 1000} ms`,
      onclick: () => nudge(delta) }, text);
    const del = h("button", { type: "button", class: "danger", hook: "trial-label-delete" }, "Delete label");
    del.addEventListener("click", () => {
      if (del.dataset.confirm !== "yes") {
        del.dataset.confirm = "yes";
        del.textContent = "Confirm: delete";
        setTimeout(() => { if (del.isConnected) { del.dataset.confirm = ""; del.textContent = "Delete label"; } }, 4000);
        return;
      }
      busy(del, "Deleting…", () => deleteLabel(label.id));
    });
    replace(editor, h("div", { class: "review-editor" },
      h("p", { class: "small", hook: "trial-selected" }, h("strong", {}, `Label ${label.id}`),
        ` at ${shown(label)}`, state.pending && state.pending.id === label.id
          ? h("span", { class: "muted" }, ` (moving ${signed(state.pending.delta)}…)`) : null),
      h("div", { class: "row" },
        h("div", { class: "review-field" }, h("span", { id: "trial-nudge-title" }, "Move in time"),
          h("div", { class: "review-nudges", role: "group", "aria-labelledby": "trial-nudge-title" },
            nudgeBtn(-NUDGE_BIG_S, "−500 ms", "trial-nudge-back-big"), nudgeBtn(-NUDGE_S, "−50 ms", "trial-nudge-back"),
            nudgeBtn(NUDGE_S, "+50 ms", "trial-nudge-forward"), nudgeBtn(NUDGE_BIG_S, "+500 ms", "trial-nudge-forward-big"))),
        h("label", { for: "trial-label-mode" }, "Mode", mode), del)));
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
    if (!state.includeDeleted) { replace(historyEl, h("p", { class: "small muted" },
      `Label ${id} was deleted; tick "Show deleted labels" to see its history.`)); }
  }

  async function addLabel() {
    const t = Number(addTime.value);
    if (state.origin === null) { showError(new Error("This trial has no samples to label yet.")); return; }
    if (addTime.value === "" || !Number.isFinite(t) || t < 0 || (state.duration !== null && t > state.duration)) {
      addTime.setAttribute("aria-invalid", "true");
      showError(new Error(`Give a time between 0 and ${state.duration === null ? "the end" : sec(state.duration)}.`));
      return;
    }
    addTime.removeAttribute("aria-invalid");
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

  // --- history ----------------------------------------------------------------------------
  async function loadHistory() {
    const id = state.selectedId;
    const seq = ++state.seq.history;
    if (id === null) {
      replace(historyEl, h("p", { class: "small muted" }, "No label selected."));
      return;
    }
    try {
      const entries = await api.get(`/labels/${id}/history`, {}, { signal: page.controllerFor("history") });
      if (seq !== state.seq.history) return;
      replace(historyEl, h("ol", { class: "review-history", hook: "trial-history-list" },
        entries.slice().reverse().map((e) => h("li", { hook: "trial-history-entry" },
          h("div", {}, h("strong", {}, e.action), " by ", e.actor_email || "an unknown user",
            h("span", { class: "muted small" }, ` · ${when(e.at)}`)),
          h("div", { class: "small" }, change(e))))));
    } catch (err) {
      if (isAbort(err) || seq !== state.seq.history) return;
      replace(historyEl, h("p", { class: "field-error" }, `The history could not be loaded: ${err.message}`));
    }
  }

  function change(entry) {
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

  return { labelList, editor, historyEl, addTime, addForm, deletedBox,
    refresh, render, renderEditor, loadHistory, select, deselect, nudge, relabel, moveLabelTo,
    saveOnLeave };
}
