// Trial review (#/trials/<id>): the timeline (θ, θ̇, GRF, events, GT vs FSM bands), jumps
// between disagreements of labels and FSM, label corrections (nudge, drag, re-label, delete,
// add) with their history, and the accuracy per transition with any threshold set.
// Times on this page count from the trial's first sample (the figure's meta.time_origin_s).

import * as api from "../api.js";
import {
  MODE_COLORS, MODES, TRANSITIONS, badge, busy, empty, h, modeChip, replace, showError, table, when,
} from "../dom.js";
import { drawFigure, plotly, purge } from "../charts/plot.js";

const NUDGE_S = 0.05;
const NUDGE_BIG_S = 0.5;
const NUDGE_SEND_MS = 450;     // a burst of nudges becomes one correction
const ZOOM_FETCH_MS = 250;     // debounce of the windowed re-request after zoom/pan
const GT_ROW = "labels (GT)";
const MAX_LABEL_LINES = 60;
const MODE_KEYS = Object.fromEntries(Object.entries(MODES).map(([m, meta]) => [meta.key, m]));

const sec = (t) => `${t.toFixed(2)} s`;
const signed = (t) => `${t >= 0 ? "+" : "−"}${Math.abs(t).toFixed(2)} s`;
const isAbort = (err) => err && err.name === "AbortError";
const round6 = (t) => Math.round(t * 1e6) / 1e6;
const modeName = (mode) => (MODES[mode] ? MODES[mode].label.toLowerCase() : "no mode");

function clientId() {
  const bytes = crypto.getRandomValues(new Uint8Array(8));
  return `review-${Array.from(bytes, (b) => b.toString(16).padStart(2, "0")).join("")}`;
}

function modeSelect(hookName, value, label) {
  return h("select", { hook: hookName, "aria-label": label },
    Object.entries(MODES).map(([mode, meta]) =>
      h("option", { value: mode, selected: mode === value }, `${meta.label} (${meta.key})`)));
}

export async function render(main, ctx) {
  plotly(); // fail early and readably when plotly.js did not load
  const trialId = Number(ctx.params[0]);
  const trial = await api.get(`/trials/${trialId}`, {}, { signal: ctx.signal });
  const visit = await api.get(`/sessions/${trial.session_id}`, {}, { signal: ctx.signal });
  const [subject, sets] = await Promise.all([
    api.get(`/subjects/${visit.subject_id}`, {}, { signal: ctx.signal }),
    api.get(`/subjects/${visit.subject_id}/threshold-sets`, {}, { signal: ctx.signal }),
  ]);

  const state = {
    trial, labels: [], includeDeleted: false, selectedId: null, pending: null, cursor: null,
    origin: null, duration: null, view: null, figure: null, disagreements: [], current: -1,
    setId: null, timers: {}, controllers: {}, seq: { timeline: 0, evaluation: 0, history: 0 },
    listening: false,
  };
  const approved = sets.find((s) => s.status === "approved");
  const asked = Number(ctx.query.threshold_set_id);
  state.setId = sets.some((s) => s.id === asked) ? asked : (approved ? approved.id : null);

  // --- skeleton --------------------------------------------------------------------------
  const setSelect = h("select", { hook: "trial-threshold-set", id: "trial-threshold-set" },
    h("option", { value: "" }, "Table I defaults"),
    sets.map((s) => h("option", { value: String(s.id), selected: s.id === state.setId },
      `v${s.version} · ${s.status} · ${s.source_method}`)));
  const plotEl = h("div", { class: "plot review-plot", hook: "trial-timeline" });
  const plotStatus = h("p", { class: "muted small review-status", hook: "trial-timeline-status",
    "aria-live": "polite" });
  const plotMessage = h("div", { hook: "trial-timeline-message" });
  const where = h("span", { hook: "trial-disagreement", class: "review-where", "aria-live": "polite" },
    "Disagreements: loading…");
  const prevBtn = h("button", { type: "button", hook: "trial-prev", onclick: () => jump(-1) },
    "◀ Previous", h("kbd", {}, "P"));
  const nextBtn = h("button", { type: "button", hook: "trial-next", onclick: () => jump(1) },
    "Next", h("kbd", {}, "N"), " ▶");
  const wholeBtn = h("button", { type: "button", hook: "trial-whole", onclick: () => showWindow(null) },
    "Whole trial");
  const labelList = h("div", { class: "review-labels", hook: "trial-labels" });
  const editor = h("div", { hook: "trial-label-editor" });
  const historyEl = h("div", { hook: "trial-history" });
  const accuracyEl = h("div", { hook: "trial-evaluation" });
  const detectionsEl = h("div", { hook: "trial-detections" });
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
    onchange: async () => { state.includeDeleted = deletedBox.checked; await refreshLabels(); } });

  replace(main,
    h("header", { class: "review-head" },
      h("p", { class: "small" }, h("a", { href: `#/subjects/${subject.id}`, hook: "trial-subject-link" },
        `← Subject ${subject.code}`)),
      h("h1", {}, `Trial ${trial.number} of ${subject.code}`,
        h("span", { class: "muted review-sub" }, ` · session ${visit.id}`)),
      metadata(trial, visit, subject)),
    h("section", { class: "panel review-toolbar", "aria-label": "Review controls" },
      h("label", { for: "trial-threshold-set" }, "Thresholds (FSM replay and evaluation)", setSelect),
      h("div", { class: "review-nav", role: "group", "aria-label": "Disagreements of labels and FSM" },
        prevBtn, nextBtn, wholeBtn, where),
      h("p", { class: "review-keys small muted", hook: "trial-keys" },
        h("kbd", {}, "N"), "/", h("kbd", {}, "]"), " next disagreement · ",
        h("kbd", {}, "P"), "/", h("kbd", {}, "["), " previous · ",
        h("kbd", {}, "←"), h("kbd", {}, "→"), " move the selected label 50 ms (",
        h("kbd", {}, "Shift"), " 500 ms) · ",
        h("kbd", {}, "W"), h("kbd", {}, "S"), h("kbd", {}, "A"), h("kbd", {}, "D"),
        " change its mode · ", h("kbd", {}, "Esc"), " deselect · click a label's line, then drag it · "
        + "click a curve to set the cursor")),
    h("section", { class: "panel review-plot-panel", "aria-label": "Timeline" },
      plotStatus, plotMessage, plotEl),
    h("div", { class: "review-grid" },
      h("section", { class: "panel", "aria-labelledby": "trial-labels-title" },
        h("div", { class: "row review-panel-head" },
          h("h2", { id: "trial-labels-title", class: "grow" }, "Labels"),
          h("label", { class: "inline small" }, deletedBox, "Show deleted labels")),
        labelList, editor,
        addForm,
        h("h3", {}, "History of the selected label"), historyEl),
      h("section", { class: "panel", "aria-labelledby": "trial-eval-title" },
        h("h2", { id: "trial-eval-title" }, "Accuracy per transition"),
        accuracyEl, detectionsEl)));

  setSelect.addEventListener("change", () => {
    state.setId = setSelect.value ? Number(setSelect.value) : null;
    refreshAnalysis();
  });

  // --- requests ---------------------------------------------------------------------------
  function controllerFor(name) {
    if (state.controllers[name]) state.controllers[name].abort();
    const controller = new AbortController();
    state.controllers[name] = controller;
    return controller.signal;
  }
  ctx.signal.addEventListener("abort", () => Object.values(state.controllers).forEach((c) => c.abort()));

  function maxPoints() {
    return Math.max(800, Math.min(4000, Math.round((plotEl.clientWidth || 1200) * 2)));
  }

  async function loadTimeline(view) {
    if (ctx.signal.aborted) return;
    const seq = ++state.seq.timeline;
    const query = { max_points: maxPoints() };
    if (state.setId !== null) query.threshold_set_id = state.setId;
    else query.table_i = true;
    if (view) { query.t0 = view[0].toFixed(3); query.t1 = view[1].toFixed(3); }
    plotEl.dataset.maxPoints = String(query.max_points);
    plotStatus.textContent = view ? `Loading ${sec(view[0])} – ${sec(view[1])}…` : "Loading the timeline…";
    plotEl.dataset.loading = "true";
    try {
      const figure = await api.get(`/plots/trials/${trialId}/timeline`, query,
        { signal: controllerFor("timeline") });
      if (seq !== state.seq.timeline) return;
      const meta = figure.layout.meta || {};
      state.figure = figure;
      state.origin = meta.time_origin_s;
      if (!view) state.duration = meta.window_s[1];
      state.view = view;
      state.disagreements = meta.disagreements || [];
      replace(plotMessage);
      await draw();
      plotStatus.textContent = `${(meta.n_samples || 0).toLocaleString()} samples; showing `
        + `${meta.step === 1 ? "every sample" : `1 in ${meta.step} samples`} of ${sec(meta.window_s[0])} – `
        + `${sec(meta.window_s[1])}. ${meta.threshold_set ? `FSM replay with ${meta.threshold_set.caption}.` : ""}`;
      updateWhere();
      if (state.labels.length || state.origin !== null) renderLabels();
      plotEl.dataset.loading = "false";
    } catch (err) {
      if (isAbort(err) || seq !== state.seq.timeline) return;
      plotStatus.textContent = "";
      plotEl.dataset.loading = "false";
      if (err.status === 409 && !state.figure) {
        purge(plotEl);
        plotEl.hidden = true;
        replace(plotMessage, empty("This trial has no samples yet",
          "Record it on the live page (the exoskeleton streams its samples there), or import a trial "
          + "file from the subject's page.",
          h("a", { class: "button", href: "#/live" }, "Open the live page"),
          h("a", { class: "button", href: `#/subjects/${subject.id}` }, "Subject page")));
        replace(where, "Disagreements: none (no samples).");
        prevBtn.disabled = nextBtn.disabled = wholeBtn.disabled = true;
        addForm.hidden = true; // nothing to place a label on yet
        renderLabels();
      } else {
        replace(plotMessage, h("p", { class: "field-error", hook: "trial-timeline-error", role: "alert" },
          `The timeline could not be drawn: ${err.message}`));
      }
    }
  }

  async function loadEvaluation() {
    if (ctx.signal.aborted) return;
    const seq = ++state.seq.evaluation;
    const query = state.setId !== null ? { threshold_set_id: state.setId } : {};
    accuracyEl.setAttribute("aria-busy", "true");
    try {
      const report = await api.get(`/trials/${trialId}/evaluation`, query,
        { signal: controllerFor("evaluation") });
      if (seq !== state.seq.evaluation) return;
      replace(accuracyEl, accuracyTable(report));
      replace(detectionsEl, detectionsTable(report));
    } catch (err) {
      if (isAbort(err) || seq !== state.seq.evaluation) return;
      const next = err.status === 409 && /no labels/i.test(err.message)
        ? " Add labels below, or label the trial on the live page while it is recorded." : "";
      replace(accuracyEl, h("p", { class: "review-error", hook: "trial-evaluation-error", role: "status" },
        `No evaluation: ${err.message}${next}`));
      replace(detectionsEl);
    } finally {
      if (seq === state.seq.evaluation) accuracyEl.removeAttribute("aria-busy");
    }
  }

  async function refreshLabels() {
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
    renderLabels();
    renderEditor();
  }

  function refreshAnalysis() {
    loadTimeline(state.view);
    loadEvaluation();
  }

  async function afterEdit(labelId) {
    if (ctx.signal.aborted) return;
    await refreshLabels();
    if (labelId !== undefined) select(labelId, { reveal: false });
    refreshAnalysis();
  }

  // --- the plot ---------------------------------------------------------------------------
  const rel = (label) => label.corrected_t_s - state.origin + (state.pending && state.pending.id === label.id
    ? state.pending.delta : 0);
  const active = () => state.labels.filter((l) => !l.deleted_at);

  function composed() {
    const { data, layout } = state.figure;
    const base = layout.shapes || [];
    const labels = state.origin === null ? [] : active();
    const shapes = [...base];
    const disagreement = state.disagreements[state.current];
    if (disagreement) {
      shapes.push({ type: "rect", name: "current disagreement", xref: "x", yref: "paper",
        x0: disagreement.t0, x1: Math.max(disagreement.t1, disagreement.t0 + 0.02), y0: 0, y1: 1,
        fillcolor: "#D55E00", opacity: 0.12, line: { width: 0 }, layer: "below" });
    }
    if (state.cursor !== null) {
      shapes.push({ type: "line", name: "cursor", xref: "x", yref: "paper", x0: state.cursor,
        x1: state.cursor, y0: 0, y1: 1, line: { color: "#1b2430", width: 1, dash: "dash" } });
    }
    const firstLabelShape = shapes.length;
    // a line per label while they are few enough in view to tell apart (the markers stay)
    const view = state.view || [0, state.duration === null ? Infinity : state.duration];
    const inView = labels.filter((l) => rel(l) >= view[0] && rel(l) <= view[1]).length;
    const lines = inView <= MAX_LABEL_LINES ? labels
      : labels.filter((l) => l.id === state.selectedId);
    for (const label of lines) {
      const selected = label.id === state.selectedId;
      const x = rel(label);
      shapes.push({ type: "line", name: `label ${label.id}`, xref: "x", yref: "paper", x0: x, x1: x,
        y0: 0, y1: 1, editable: true, layer: "above", opacity: selected ? 1 : 0.55,
        line: { color: selected ? "#1b2430" : MODE_COLORS[label.mode], width: selected ? 2.5 : 1 } });
    }
    state.firstLabelShape = firstLabelShape;
    state.shapeLabels = lines.map((l) => l.id);
    const marks = {
      type: "scatter", mode: "markers+text", name: "labels (click to select)", xaxis: "x4", yaxis: "y4",
      x: labels.map(rel), y: labels.map(() => GT_ROW), customdata: labels.map((l) => l.id),
      text: labels.map((l) => MODES[l.mode].key), textfont: { color: "#1b2430", size: 11 },
      textposition: "middle center", cliponaxis: false,
      marker: { size: labels.map((l) => (l.id === state.selectedId ? 22 : 17)), color: "#ffffff",
        line: { width: labels.map((l) => (l.id === state.selectedId ? 3 : 2)),
          color: labels.map((l) => (l.id === state.selectedId ? "#1b2430" : MODE_COLORS[l.mode])) } },
      hovertext: labels.map((l) => `Label ${l.id}: ${MODES[l.mode].label} from ${sec(rel(l))}<br>click to select`),
      hoverinfo: "text", legendgroup: "labels", showlegend: labels.length > 0,
    };
    const caption = layout.meta && layout.meta.threshold_set ? layout.meta.threshold_set.caption : "";
    const out = { ...layout, shapes, uirevision: `trial-${trialId}`, height: 760,
      title: { ...(layout.title || {}), text: `Labels (GT) vs FSM replay with ${caption}` },
      margin: { t: 50, r: 20, b: 50, l: 70 }, legend: { ...(layout.legend || {}), groupclick: "toggleitem" } };
    if (state.view) {
      for (const axis of ["xaxis", "xaxis2", "xaxis3", "xaxis4"]) {
        out[axis] = { ...(layout[axis] || {}), range: [...state.view], autorange: false };
      }
    }
    return { data: [...data, marks], layout: out };
  }

  async function draw() {
    if (!state.figure) return;
    plotEl.hidden = false;
    await drawFigure(plotEl, composed(), { scrollZoom: false, doubleClick: "autosize" });
    plotEl.dataset.window = state.view ? state.view.map((t) => t.toFixed(2)).join(",") : "all";
    if (!state.listening) {
      state.listening = true;
      plotEl.on("plotly_relayout", onRelayout);
      plotEl.on("plotly_click", onClick);
    }
  }

  function onClick(event) {
    const point = event && event.points && event.points[0];
    if (!point || !point.data || point.data.type !== "scatter") return; // a bar's x is its length
    if (point.data.name === "labels (click to select)" && point.customdata !== undefined) {
      select(Number(point.customdata), { reveal: false });
      return;
    }
    if (typeof point.x === "number") setCursor(point.x);
  }

  function setCursor(t) {
    state.cursor = Math.max(0, state.duration !== null ? Math.min(t, state.duration) : t);
    addTime.value = state.cursor.toFixed(2);
    draw();
  }

  function onRelayout(event) {
    for (const key of Object.keys(event || {})) {
      const moved = key.match(/^shapes\[(\d+)\]\.x[01]$/);
      if (moved) { // a label line was dragged (or one of its ends)
        const k = Number(moved[1]);
        const id = state.shapeLabels[k - state.firstLabelShape];
        const x = event[`shapes[${k}].x0`] ?? event[`shapes[${k}].x1`];
        if (id !== undefined) moveLabelTo(id, Number(x));
        return;
      }
    }
    const range = rangeOf(event);
    if (range === null) return;
    clearTimeout(state.timers.zoom);
    state.timers.zoom = setTimeout(() => {
      if (range === "all") showWindow(null, { keepCurrent: true });
      else showWindow(range, { keepCurrent: true });
    }, ZOOM_FETCH_MS);
  }

  function rangeOf(event) {
    for (const [key, value] of Object.entries(event || {})) {
      if (/^xaxis\d*\.autorange$/.test(key) && value) return "all";
      const whole = key.match(/^xaxis\d*\.range$/);
      if (whole && Array.isArray(value)) return [Number(value[0]), Number(value[1])];
      const start = key.match(/^(xaxis\d*)\.range\[0\]$/);
      if (start) return [Number(value), Number(event[`${start[1]}.range[1]`])];
    }
    return null;
  }

  function showWindow(range, { keepCurrent = false } = {}) {
    if (!keepCurrent) state.current = range ? state.current : -1;
    if (range) {
      let [t0, t1] = range;
      if (state.duration !== null) { t0 = Math.max(0, t0); t1 = Math.min(state.duration, t1); }
      if (!(t1 > t0) || (state.duration !== null && t0 <= 0 && t1 >= state.duration)) range = null;
      else range = [t0, t1];
    }
    if (!range && !state.view && keepCurrent) return; // already the whole trial
    return loadTimeline(range);
  }

  // --- disagreements ----------------------------------------------------------------------
  function jump(direction) {
    const list = state.disagreements;
    if (!list.length) { updateWhere(); return; }
    let next = state.current + direction;
    if (state.current < 0) {
      const ref = state.view ? (state.view[0] + state.view[1]) / 2 : (direction > 0 ? -Infinity : Infinity);
      next = direction > 0 ? list.findIndex((d) => d.t0 > ref) : list.findLastIndex((d) => d.t1 < ref);
    }
    if (next < 0 || next >= list.length) {
      replace(where, direction > 0 ? "No later disagreement in this trial." : "No earlier disagreement in this trial.");
      return;
    }
    state.current = next;
    const d = list[next];
    const pad = Math.max(2, (d.t1 - d.t0) * 0.5);
    showWindow([d.t0 - pad, d.t1 + pad], { keepCurrent: true });
  }

  function updateWhere() {
    const list = state.disagreements;
    if (!state.labels.some((l) => !l.deleted_at)) {
      replace(where, "Disagreements: none to show (the trial has no labels).");
    } else if (!list.length) {
      replace(where, "Labels and FSM agree over the whole trial.");
    } else if (state.current < 0) {
      replace(where, `${list.length} disagreement${list.length === 1 ? "" : "s"} of labels and FSM; press N for the next.`);
    } else {
      const d = list[state.current];
      replace(where, h("strong", {}, `${state.current + 1} of ${list.length}: `),
        `labels say ${modeName(d.gt)}, FSM says ${modeName(d.fsm)}, ${sec(d.t0)} – ${sec(d.t1)} `
        + `(${sec(d.t1 - d.t0)})`);
    }
    prevBtn.disabled = nextBtn.disabled = !list.length;
  }

  // --- labels -----------------------------------------------------------------------------
  const shown = (label) => (state.origin === null ? `${label.corrected_t_s.toFixed(2)} (server time)` : sec(rel(label)));

  function renderLabels() {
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
    renderLabels();
    renderEditor();
    loadHistory();
    const label = selectedLabel();
    if (reveal && label && state.origin !== null && !label.deleted_at) {
      const x = rel(label);
      const view = state.view || [0, state.duration || x];
      if (x < view[0] || x > view[1] || !state.view) {
        showWindow([x - 5, x + 5], { keepCurrent: true });
        return;
      }
    }
    draw();
  }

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

  function nudge(delta) {
    const label = selectedLabel();
    if (!label || label.deleted_at || state.origin === null) return;
    if (!state.pending || state.pending.id !== label.id) state.pending = { id: label.id, delta: 0 };
    state.pending.delta = Math.round((state.pending.delta + delta) * 1000) / 1000;
    clearTimeout(state.timers.nudge);
    state.timers.nudge = setTimeout(flushNudge, NUDGE_SEND_MS);
    renderLabels();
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

  async function loadHistory() {
    const id = state.selectedId;
    const seq = ++state.seq.history;
    if (id === null) {
      replace(historyEl, h("p", { class: "small muted" }, "No label selected."));
      return;
    }
    try {
      const entries = await api.get(`/labels/${id}/history`, {}, { signal: controllerFor("history") });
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

  // --- evaluation tables -------------------------------------------------------------------
  function accuracyTable(report) {
    const detections = (report.trials && report.trials[0] ? report.trials[0].detections : []);
    const rows = TRANSITIONS.map((t) => {
      const counts = report.transitions[t] || { correct: 0, total: 0, accuracy: null };
      const delays = detections.filter((d) => d.transition === t && d.detected && d.delay_s !== null)
        .map((d) => d.delay_s);
      return { t, ...counts, delay: delays.length ? delays.reduce((a, b) => a + b, 0) / delays.length : null };
    });
    const pctText = (a) => (a === null || a === undefined ? "—" : `${a.toFixed(1)} %`);
    const grade = (r) => (r.total === 0 ? badge("none labelled", "neutral")
      : badge(pctText(r.accuracy), r.accuracy >= 99.95 ? "ok" : r.accuracy >= 50 ? "warn" : "bad"));
    const out = table([
      { label: "Transition", value: (r) => h("strong", {}, r.t) },
      { label: "Detected / total", value: (r) => `${r.correct} / ${r.total}`, num: true },
      { label: "Accuracy", value: grade, num: true },
      { label: "Mean delay", value: (r) => (r.delay === null ? "—" : signed(r.delay)), num: true },
    ], rows, { hookName: "trial-accuracy", rowHook: (r) => ({ transition: r.t }),
      caption: `FSM replay with ${report.threshold_set.source === "table_i" ? "the Table I defaults"
        : `threshold set v${report.threshold_set.version}`}; detection window ${sec(report.trials[0].window_s)}.` });
    out.dataset.thresholdSet = report.threshold_set.id === null ? "table_i" : String(report.threshold_set.id);
    const o = report.overall;
    out.append(h("tfoot", {}, h("tr", { hook: "trial-accuracy-overall" }, h("th", { scope: "row" }, "All"),
      h("td", { class: "num" }, `${o.correct} / ${o.total}`), h("td", { class: "num" }, pctText(o.accuracy)),
      h("td", {}))));
    return out;
  }

  function detectionsTable(report) {
    const trialReport = report.trials && report.trials[0];
    const detections = trialReport ? trialReport.detections : [];
    if (!detections.length) return h("p", { class: "muted small" }, "No labelled transitions.");
    const origin = state.origin !== null ? state.origin : 0;
    return [h("h3", {}, "Labelled transitions"), table([
      { label: "Transition", value: (d) => d.transition },
      { label: "Labelled at", value: (d) => sec(d.gt_time_s - origin), num: true },
      { label: "FSM", value: (d) => (d.detected ? badge("detected", "ok") : badge("missed", "bad")) },
      { label: "Delay", value: (d) => (d.delay_s === null ? "—" : signed(d.delay_s)), num: true },
      { label: "", value: (d) => h("button", { type: "button", class: "small-button",
        "aria-label": `Show the ${d.transition} labelled at ${sec(d.gt_time_s - origin)}`,
        onclick: () => showWindow([d.gt_time_s - origin - 4, d.gt_time_s - origin + 4]) }, "Show") },
    ], detections, { hookName: "trial-detection-table", rowHook: (d) => ({ transition: d.transition }) })];
  }

  // --- keyboard -----------------------------------------------------------------------------
  function onKey(event) {
    if (event.defaultPrevented || event.ctrlKey || event.metaKey || event.altKey) return;
    const target = event.target;
    if (target && (target.isContentEditable || ["INPUT", "SELECT", "TEXTAREA"].includes(target.tagName))) return;
    if (document.querySelector("dialog[open]")) return;
    const key = event.key;
    let done = true;
    if (key === "n" || key === "N" || key === "]") jump(1);
    else if (key === "p" || key === "P" || key === "[") jump(-1);
    else if (key === "ArrowRight" && state.selectedId !== null) nudge(event.shiftKey ? NUDGE_BIG_S : NUDGE_S);
    else if (key === "ArrowLeft" && state.selectedId !== null) nudge(-(event.shiftKey ? NUDGE_BIG_S : NUDGE_S));
    else if (MODE_KEYS[key.toUpperCase()] && state.selectedId !== null && !event.shiftKey) {
      relabel(state.selectedId, MODE_KEYS[key.toUpperCase()]);
    } else if (key === "Escape" && state.selectedId !== null) {
      flushNudge();
      state.selectedId = null;
      renderLabels(); renderEditor(); loadHistory(); draw();
    } else done = false;
    if (done) event.preventDefault();
  }
  document.addEventListener("keydown", onKey);

  // --- start --------------------------------------------------------------------------------
  renderEditor();
  loadHistory();
  await refreshLabels();
  loadTimeline(null);
  loadEvaluation();

  return () => {
    document.removeEventListener("keydown", onKey);
    Object.values(state.timers).forEach((t) => clearTimeout(t));
    const pending = state.pending;
    const label = pending && state.labels.find((l) => l.id === pending.id);
    if (label && pending.delta) { // a move still waiting for its debounce is sent, not lost
      api.patch(`/labels/${label.id}`, { t_s: round6(label.pressed_t_s + pending.delta) })
        .catch((err) => showError(err, "The last label move could not be saved"));
    }
    purge(plotEl);
  };
}

function metadata(trial, visit, subject) {
  const duration = trial.sample_rate_hz ? trial.sample_count / trial.sample_rate_hz : null;
  const missing = trial.missing_seqs || [];
  const item = (term, ...value) => h("div", {}, h("dt", {}, term), h("dd", {}, ...value));
  return h("dl", { class: "review-meta", hook: "trial-meta" },
    item("Subject", h("a", { href: `#/subjects/${subject.id}` }, subject.code)),
    item("Session", `${visit.id}, started ${when(visit.started_at)}`, visit.ended_at ? "" : " (open)"),
    item("Trial", `${trial.number}${trial.name ? ` · ${trial.name}` : ""}`),
    item("Status", h("span", { hook: "trial-status" }, badge(trial.status,
      trial.status === "recording" ? "warn" : "neutral"))),
    item("Samples", h("span", { hook: "trial-samples" }, `${trial.sample_count.toLocaleString()}`),
      trial.sample_rate_hz ? ` at ${trial.sample_rate_hz} Hz` : "",
      duration !== null ? ` (${duration >= 120 ? `${(duration / 60).toFixed(1)} min` : sec(duration)})` : ""),
    item("Missing seqs", h("span", { hook: "trial-missing" }, missing.length
      ? badge(`${missing.length}: ${missing.slice(0, 8).join(", ")}${missing.length > 8 ? " …" : ""}`, "bad")
      : badge("none", "ok"))),
    item("Labels", h("span", { hook: "trial-label-count" }, String(trial.label_count))));
}
