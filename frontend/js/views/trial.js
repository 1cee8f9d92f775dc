// Trial review (#/trials/<id>): the timeline (θ, θ̇, GRF, events, GT vs FSM bands, the threshold
// in force at each judged event), jumps between disagreements of labels and FSM, why each
// transition was missed or switched falsely (beside a second set to compare with), label
// corrections (nudge, drag, re-label, delete, add) with their history, and the accuracy per
// transition with any threshold set.
// Times on this page count from the trial's start (trial.time_origin_s; for a live trial the
// moment it was started, as the live page counts; docs/api.md "Trial time").
// This module loads the trial and lays the page out; js/review/timeline.js, explain.js,
// labels.js and accuracy.js fill their parts and call each other through `page`.

import * as api from "../api.js";
import { MODES, badge, h, replace, when } from "../dom.js";
import { plotly, purge } from "../charts/plot.js";
import { createAccuracy } from "../review/accuracy.js";
import { sec } from "../review/common.js";
import { createExplain } from "../review/explain.js";
import { NUDGE_BIG_S, NUDGE_S } from "../review/label-editor.js";
import { createLabels } from "../review/labels.js";
import { createTimeline } from "../review/timeline.js";

const MODE_KEYS = Object.fromEntries(Object.entries(MODES).map(([m, meta]) => [meta.key, m]));

/** The trial, its session (visit), its subject and the subject's threshold sets. */
async function fetchTrial(trialId, signal) {
  const trial = await api.get(`/trials/${trialId}`, {}, { signal });
  const visit = await api.get(`/sessions/${trial.session_id}`, {}, { signal });
  const [subject, sets] = await Promise.all([
    api.get(`/subjects/${visit.subject_id}`, {}, { signal }),
    api.get(`/subjects/${visit.subject_id}/threshold-sets`, {}, { signal }),
  ]);
  return { trial, visit, subject, sets };
}

/** The page state shared by js/review/; the set asked for in the address, else the approved one. */
function reviewState(trial, sets, askedSetId) {
  const state = {
    trial, labels: [], includeDeleted: false, selectedId: null, pending: null, cursor: null,
    origin: trial.time_origin_s ?? null, duration: null, view: null, figure: null, disagreements: [], current: -1,
    setId: null, compareId: null, timers: {}, controllers: {},
    seq: { timeline: 0, evaluation: 0, history: 0 },
    listening: false,
  };
  const approved = sets.find((s) => s.status === "approved");
  state.setId = sets.some((s) => s.id === askedSetId) ? askedSetId : (approved ? approved.id : null);
  return state;
}

function setChooser(sets, state) {
  return h("select", { hook: "trial-threshold-set", id: "trial-threshold-set" },
    h("option", { value: "" }, "Table I defaults"),
    sets.map((s) => h("option", { value: String(s.id), selected: s.id === state.setId },
      `v${s.version} · ${s.status} · ${s.source_method}`)));
}

/** The set whose explanations stand beside: none, Table I ("table_i") or a set's id. */
function compareChooser(sets) {
  return h("select", { hook: "trial-compare-set", id: "trial-compare-set" },
    h("option", { value: "" }, "nothing (one column)"),
    h("option", { value: "table_i" }, "Table I defaults"),
    sets.map((s) => h("option", { value: String(s.id) },
      `v${s.version} · ${s.status} · ${s.source_method}`)));
}

function whyPanel(explain, compareSelect) {
  return h("section", { class: "panel", "aria-labelledby": "trial-why-title" },
    h("div", { class: "row review-panel-head" },
      h("h2", { id: "trial-why-title", class: "grow" }, "Why missed, late or false"),
      h("label", { for: "trial-compare-set", class: "inline small" }, "Compare with ", compareSelect)),
    h("p", { class: "small muted review-why-intro" },
      "On the θ and θ̇ plots a short line marks the threshold in force at each event the FSM "
      + "judged (ICF-1 at each MHF and ICF-2 at each heel strike on θ, ICF-3 at each THR entry on θ̇), "
      + "with a dotted line from the event's value to it; hover for the decision."),
    explain.el);
}

function reviewHeader(trial, visit, subject) {
  return h("header", { class: "review-head" },
    h("p", { class: "small" }, h("a", { href: `#/subjects/${subject.id}`, hook: "trial-subject-link" },
      `← Subject ${subject.code}`)),
    h("h1", {}, `Trial ${trial.number} of ${subject.code}`,
      h("span", { class: "muted review-sub" }, ` · session ${visit.id}`)),
    metadata(trial, visit, subject),
    // Same-origin links (the session cookie authenticates them); docs/export.md.
    trial.sample_count > 0
      ? h("p", { class: "small review-downloads", hook: "trial-downloads" }, "Download: ",
        h("a", { href: `${api.API}/trials/${trial.id}/export.csv`, download: "",
          hook: "trial-export-csv" }, "exotune CSV"), " · ",
        h("a", { href: `${api.API}/trials/${trial.id}/export.parquet`, download: "",
          hook: "trial-export-parquet" }, "Parquet"))
      : null);
}

function keysHint() {
  return h("p", { class: "review-keys small muted", hook: "trial-keys" },
    h("kbd", {}, "N"), "/", h("kbd", {}, "]"), " next disagreement · ",
    h("kbd", {}, "P"), "/", h("kbd", {}, "["), " previous · ",
    h("kbd", {}, "←"), h("kbd", {}, "→"), " move the selected label 50 ms (",
    h("kbd", {}, "Shift"), " 500 ms) · ",
    h("kbd", {}, "W"), h("kbd", {}, "S"), h("kbd", {}, "A"), h("kbd", {}, "D"),
    " change its mode · ", h("kbd", {}, "Esc"), " deselect · click a label's line, then drag it · "
    + "click a curve to set the cursor");
}

function toolbar(setSelect, timeline) {
  return h("section", { class: "panel review-toolbar", "aria-label": "Review controls" },
    h("label", { for: "trial-threshold-set" }, "Thresholds (FSM replay and evaluation)", setSelect),
    h("div", { class: "review-nav", role: "group", "aria-label": "Disagreements of labels and FSM" },
      timeline.prevBtn, timeline.nextBtn, timeline.wholeBtn, timeline.where),
    keysHint());
}

function labelsPanel(labels) {
  return h("section", { class: "panel", "aria-labelledby": "trial-labels-title" },
    h("div", { class: "row review-panel-head" },
      h("h2", { id: "trial-labels-title", class: "grow" }, "Labels"),
      h("label", { class: "inline small" }, labels.deletedBox, "Show deleted labels")),
    labels.labelList, labels.editor,
    labels.addForm,
    h("h3", {}, "History of the selected label"), labels.historyEl);
}

function accuracyPanel(accuracy) {
  return h("section", { class: "panel", "aria-labelledby": "trial-eval-title" },
    h("h2", { id: "trial-eval-title" }, "Accuracy per transition"),
    accuracy.accuracyEl, accuracy.detectionsEl);
}

/** The page's keys (outside form fields and dialogs): jumps, nudges, modes, Esc. */
function keyHandler(state, timeline, labels) {
  return (event) => {
    if (event.defaultPrevented || event.ctrlKey || event.metaKey || event.altKey) return;
    const target = event.target;
    if (target && (target.isContentEditable || ["INPUT", "SELECT", "TEXTAREA"].includes(target.tagName))) return;
    if (document.querySelector("dialog[open]")) return;
    const key = event.key;
    let done = true;
    if (key === "n" || key === "N" || key === "]") timeline.jump(1);
    else if (key === "p" || key === "P" || key === "[") timeline.jump(-1);
    else if (key === "ArrowRight" && state.selectedId !== null) labels.nudge(event.shiftKey ? NUDGE_BIG_S : NUDGE_S);
    else if (key === "ArrowLeft" && state.selectedId !== null) labels.nudge(-(event.shiftKey ? NUDGE_BIG_S : NUDGE_S));
    else if (MODE_KEYS[key.toUpperCase()] && state.selectedId !== null && !event.shiftKey) {
      labels.relabel(state.selectedId, MODE_KEYS[key.toUpperCase()]);
    } else if (key === "Escape" && state.selectedId !== null) {
      labels.deselect();
    } else done = false;
    if (done) event.preventDefault();
  };
}

export async function render(main, ctx) {
  plotly(); // fail early and readably when plotly.js did not load
  const trialId = Number(ctx.params[0]);
  const { trial, visit, subject, sets } = await fetchTrial(trialId, ctx.signal);
  const state = reviewState(trial, sets, Number(ctx.query.threshold_set_id));

  // One request of each kind at a time: a newer one aborts the one still running.
  function controllerFor(name) {
    if (state.controllers[name]) state.controllers[name].abort();
    const controller = new AbortController();
    state.controllers[name] = controller;
    return controller.signal;
  }
  ctx.signal.addEventListener("abort", () => Object.values(state.controllers).forEach((c) => c.abort()));

  const page = { ctx, main, trialId, subject, state, controllerFor };
  const timeline = page.timeline = createTimeline(page);
  const labels = page.labels = createLabels(page);
  const accuracy = page.accuracy = createAccuracy(page);
  const explain = page.explain = createExplain(page);
  page.refreshAnalysis = () => {
    timeline.load(state.view);
    accuracy.load();
  };

  const setSelect = setChooser(sets, state);
  const compareSelect = compareChooser(sets);
  replace(main,
    reviewHeader(trial, visit, subject),
    toolbar(setSelect, timeline),
    h("section", { class: "panel review-plot-panel", "aria-label": "Timeline" },
      timeline.plotStatus, timeline.plotMessage, timeline.plotEl),
    whyPanel(explain, compareSelect),
    h("div", { class: "review-grid" }, labelsPanel(labels), accuracyPanel(accuracy)));
  setSelect.addEventListener("change", () => {
    state.setId = setSelect.value ? Number(setSelect.value) : null;
    page.refreshAnalysis();
  });
  compareSelect.addEventListener("change", () => {
    const value = compareSelect.value;
    state.compareId = value === "" ? null : value === "table_i" ? "table_i" : Number(value);
    timeline.load(state.view);
  });
  const onKey = keyHandler(state, timeline, labels);
  document.addEventListener("keydown", onKey);

  // --- start --------------------------------------------------------------------------------
  labels.renderEditor();
  labels.loadHistory();
  await labels.refresh();
  timeline.load(null);
  accuracy.load();

  return () => {
    document.removeEventListener("keydown", onKey);
    Object.values(state.timers).forEach((t) => clearTimeout(t));
    labels.saveOnLeave();
    purge(timeline.plotEl);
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
