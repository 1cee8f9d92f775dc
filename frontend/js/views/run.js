// A personalization run (#/runs/<id>): what it waits for, the candidate of each step (thresholds,
// what changed from the step before), its convergence across steps (best J per trial, per pair), the
// scoreboard of approved vs candidate on the live trials, and — for a clinician — approving the
// candidate with the job page's signature dialog (js/tuning/approval.js). Polled every 2 s while
// the run is active.

import * as api from "../api.js";
import { purge } from "../charts/plot.js";
import { drawConvergence } from "../charts/run-convergence.js";
import { TRANSITIONS, h, replace, table, when } from "../dom.js";
import { earlierNames, scoreboardView } from "../runs/scoreboard.js";
import { END_REASONS, changedList, evaluationsText, getRun, getScoreboard, methodShort, pairsText,
  runBadge, stepJob, trialsText } from "../runs/terms.js";
import { despiteOf, openApproval } from "../tuning/approval.js";
import { facts } from "../tuning/results.js";
import { num, setBadge, unitOf } from "../tuning/terms.js";

const POLL_MS = 2000;
const CHANGED = 1e-9;

/** What of a run, when it changes, redraws the page (its sentence is updated in place). */
const signature = (run) => JSON.stringify([run.status, run.evaluations, run.candidate,
  run.steps.map((st) => [st.number, st.job_status, st.set_id, st.best_j])]);

async function fetchAll(runId, opts) {
  const run = await getRun(runId, opts);
  const [subject, setsFull, visit, board] = await Promise.all([
    api.get(`/subjects/${run.subject_id}`, {}, opts),
    api.requestFull("GET", `/subjects/${run.subject_id}/threshold-sets`, opts),
    api.get(`/sessions/${run.session_id}`, {}, opts),
    getScoreboard(run.id, opts).catch((err) => {
      if (err.name === "AbortError") throw err;
      return { error: err.message };
    }),
  ]);
  return { run, subject, sets: setsFull.data || [], etag: setsFull.headers.get("etag"),
    numbers: new Map((visit.trials || []).map((t) => [t.id, t.number])), board };
}

function header(run, subject) {
  return h("header", { class: "panel", hook: "run-header" },
    h("p", { class: "muted small crumbs" }, h("a", { href: "#/subjects" }, "Subjects"), " / ",
      h("a", { href: `#/subjects/${subject.id}`, hook: "run-subject-link" }, subject.code), " / "),
    h("h1", {}, `Personalization run ${run.id}: ${methodShort(run.method)} ${pairsText(run.pairs)} `,
      h("span", { hook: "run-status" }, runBadge(run))),
    h("p", { class: "live-run-waiting", hook: "run-waiting", role: "status" }, run.waiting_for),
    facts([
      ["Session", h("a", { href: `#/live?subject=${run.subject_id}` }, `session ${run.session_id}`)],
      ["Started by", run.created_by_email || "—"],
      ["Started", when(run.created_at)],
      run.ended_at ? ["Ended", `${when(run.ended_at)}${run.end_reason ? `: ${END_REASONS[run.end_reason] || run.end_reason}` : ""}`] : null,
      ["Budget", `${run.budget_per_pair} evaluations per pair, ${run.step_iterations} per step`],
      ["Evaluations", h("span", { hook: "run-evaluations" }, evaluationsText(run))],
      ["Labels done after", `${run.quiet_s} s stopped without a label change, or “Labels done”`],
    ]));
}

/** The column of what the run started from: the set approved then, or the Table I defaults. */
function startLabel(start) {
  if (!start) return "Started from (no Table I for this exoskeleton)";
  return start.version === null ? "Table I defaults (no set approved)" : `Approved v${start.version} (at the run's start)`;
}

/** The thresholds per step beside the run's start; a value that changed from the column before is marked. */
function candidatesTable(run) {
  const start = run.started_from ? run.started_from.thresholds : null;
  const steps = [...run.steps].sort((a, b) => a.number - b.number).filter((st) => st.thresholds);
  const columns = [{ label: "Transition", value: (t) => h("strong", {}, t) },
    { label: startLabel(run.started_from), num: true, value: (t) => (start ? num(start[t]) : "—") }];
  steps.forEach((st, k) => {
    columns.push({ label: `Step ${st.number}`, num: true, value: (t) => {
      const before = k ? steps[k - 1].thresholds[t] : start ? start[t] : null;
      const value = st.thresholds[t];
      if (before === null || before === undefined || Math.abs(value - before) <= CHANGED) return num(value);
      return h("span", { class: "run-value-changed", dataset: { changed: "true" } },
        `${num(value)} ${value > before ? "↑" : "↓"}`);
    } });
  });
  columns.push({ label: "Unit", value: unitOf });
  const el = table(columns, TRANSITIONS, { hookName: "run-candidates", rowHook: (t) => ({ transition: t }),
    caption: "↑ / ↓: changed from the column before (for step 1, what the run started from)." });
  el.classList.add("run-candidates");
  el.querySelectorAll("[data-changed]").forEach((span) => span.closest("td").classList.add("changed"));
  return el;
}

function stepsTable(run, numberOf) {
  const pairs = run.pairs || [];
  return table([
    { label: "Step", value: (st) => String(st.number), num: true },
    { label: "Trained on", value: (st) => trialsText(st.trial_ids, numberOf) },
    { label: "Job", value: stepJob },
    ...pairs.map((pair) => ({ label: `best J per trial ${pair}`, num: true,
      value: (st) => (st.best_j_per_trial && st.best_j_per_trial[pair] !== null && st.best_j_per_trial[pair] !== undefined
        ? Number(st.best_j_per_trial[pair]).toFixed(4) : "—") })),
    { label: "Changed from the step before", value: (st) => (st.thresholds ? changedList(st.changed, "run-step-changed")
      : h("span", { class: "muted" }, "no candidate")) },
    { label: "Verdict", value: (st) => h("span", { class: "small" }, st.reason || "—") },
  ], [...run.steps].sort((a, b) => a.number - b.number), { hookName: "run-steps",
    rowHook: (st) => ({ step: String(st.number), jobStatus: st.job_status || "", setId: String(st.set_id ?? "") }) });
}

/** The candidate and, for a clinician while it is proposed, the button that signs it. */
function candidatePanel(page, data) {
  const { run, sets, subject, etag } = data;
  const section = h("section", { class: "panel", hook: "run-candidate", "aria-labelledby": "run-candidate-title" },
    h("h2", { id: "run-candidate-title" }, "Candidate"));
  if (!run.candidate) {
    section.append(h("p", { class: "muted", hook: "run-no-candidate" }, "No candidate yet: a step proposes one "
      + "when its job finds thresholds that change something."));
    return section;
  }
  const set = sets.find((x) => x.id === run.candidate.set_id);
  section.dataset.setId = String(run.candidate.set_id);
  section.append(h("p", {}, `Version ${run.candidate.version}, proposed by step ${run.candidate.step} `,
    set ? h("span", { hook: "run-candidate-status" }, setBadge(set.status)) : null));
  if (!set || set.status !== "proposed") return section;
  if (!page.ctx.hasRole("clinician")) {
    section.append(h("p", { class: "muted", hook: "run-observer-note" }, "Approving the candidate is for "
      + `clinicians; you are logged in as ${page.ctx.user.role}.`));
    return section;
  }
  const approved = sets.find((x) => x.status === "approved");
  const ready = data.board && data.board.ready_to_sign && !despiteOf(set).length;
  const approve = h("button", { type: "button", class: "primary", hook: "run-approve",
    dataset: { ready: String(Boolean(ready)) } }, ready ? "Approve the candidate…" : "Approve the candidate despite…");
  approve.addEventListener("click", () => void openApproval(page, { set, subject, etag,
    baseline: approved ? approved.thresholds.thresholds : null, opener: approve })
    .catch((err) => { if (err.name !== "AbortError") replace(section, section.firstChild, h("p", { class: "field-error" }, err.message)); }));
  section.append(h("div", { class: "row decision-actions" }, approve,
    h("span", { class: "muted small" }, "Signed with your password, with the live trials it did not "
      + "train on beside the approved set.")));
  return section;
}

export async function render(main, ctx) {
  const runId = Number(ctx.params[0]);
  const opts = { signal: ctx.signal };
  const plots = [];
  let timer = null;
  let seen = "";
  const page = { ctx, main, opts, who: (id) => `user #${id}`, reload: () => load().catch(() => {}) };

  async function load() {
    clearTimeout(timer);
    const data = await fetchAll(runId, opts);
    const { run, subject, sets, numbers, board } = data;
    seen = signature(run);
    plots.splice(0).forEach(purge);
    const conv = h("div", { class: "run-convergence", hook: "run-convergence", role: "img",
      "aria-label": "Best J per trial, per pair, after each step" });
    plots.push(conv);
    const numberOf = (id) => numbers.get(id) ?? `#${id}`;
    replace(main, h("div", { class: "tuning run-page", hook: "run-page", dataset: { runStatus: run.status,
      steps: String(run.steps.length) } },
    header(run, subject),
    candidatePanel(page, data),
    h("div", { class: "grid-2" },
      h("section", { class: "panel", "aria-labelledby": "run-conv-title" },
        h("h2", { id: "run-conv-title" }, "Convergence across steps"), conv),
      h("section", { class: "panel", "aria-labelledby": "run-cands-title" },
        h("h2", { id: "run-cands-title" }, "Candidate per step"),
        run.steps.some((st) => st.thresholds) ? candidatesTable(run)
          : h("p", { class: "muted" }, "No step has proposed thresholds yet."))),
    h("section", { class: "panel", "aria-labelledby": "run-steps-title" },
      h("h2", { id: "run-steps-title" }, "Steps"),
      run.steps.length ? stepsTable(run, numberOf) : h("p", { class: "muted", hook: "run-no-steps" },
        "No step yet: the first comes when a trial is stopped and its labels are done.")),
    h("section", { class: "panel", "aria-labelledby": "run-board-title" },
      h("h2", { id: "run-board-title" }, "Scoreboard: approved vs candidate on the live trials"),
      board.error ? h("p", { class: "field-error" }, `The scoreboard could not be loaded: ${board.error}`)
        : scoreboardView(board, "run-scoreboard", { earlier: earlierNames(run,
          (id) => (sets.find((x) => x.id === id) || {}).version) }))));
    if (!(await drawConvergence(conv, run))) {
      conv.classList.add("plot-message");
      replace(conv, h("p", { class: "muted" }, "No best J yet: each step's job adds one point per pair."));
    }
    document.title = `Run ${run.id} · ${subject.code} · exotune`;
    if (run.status === "active") timer = setTimeout(() => void poll(), POLL_MS);
  }

  async function poll() {
    try {
      const run = await getRun(runId, opts);
      const waiting = main.querySelector('[data-hook="run-waiting"]');
      if (waiting) waiting.textContent = run.waiting_for;
      // a redraw would close the signature dialog: it waits until the dialog is closed
      if (signature(run) !== seen && !main.querySelector("dialog[open]")) { await load(); return; }
    } catch (err) {
      if (err.name === "AbortError") return;
    }
    timer = setTimeout(() => void poll(), POLL_MS);
  }

  await load();
  return () => {
    clearTimeout(timer);
    plots.forEach(purge);
  };
}
