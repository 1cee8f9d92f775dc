// The live page's personalization run (docs/frontend.md, "Personalization during the session"):
// the session's run (started here by a clinician, js/live/run-form.js; read-only for observers),
// what it waits for, its steps, Stop; exploration trials of its candidate (js/live/exploration.js,
// when the server has them on); "Labels done" for the page's stopped trial; and the
// scoreboard (js/runs/scoreboard.js). The run is polled every 2 s while active, the scoreboard
// refetched when the run changes or the live socket says so ({"type": "scoreboard"}).

import * as api from "../api.js";
import { busy, h, replace, table, when } from "../dom.js";
import { changedList, evaluationsText, getRun, getScoreboard, listRuns, methodShort, pairsText,
  runBadge, stepJob, trialsText } from "../runs/terms.js";
import { earlierNames, scoreboardView } from "../runs/scoreboard.js";
import { message } from "./common.js";
import { createExploration } from "./exploration.js";
import { runForm } from "./run-form.js";

const POLL_MS = 2000;

/** What of a run, when it changes, changes the scoreboard (a step, its job, the candidate). */
const signature = (run) => (run ? JSON.stringify([run.id, run.status, run.candidate && run.candidate.set_id,
  run.steps.map((st) => [st.number, st.job_status, st.set_id])]) : "");

/** The run panel (`el`) and the scoreboard panel (`board`) on the page state `s`. */
export function createRunPanel(s, { signal, setup, say }) {
  const clinician = () => Boolean(s.user && ["clinician", "admin"].includes(s.user.role));
  const body = h("div", { hook: "live-run-body" });
  const labelsDone = h("div", { class: "live-labels-done", hook: "live-labels-done-area" });
  const r = { sessionId: null, run: null, seen: "", shown: "", numbers: new Map(), timer: null, closed: false,
    boardBusy: false, boardAgain: false, lookup: 0 };
  const numberOf = (id) => r.numbers.get(id) ?? (s.trial && s.trial.id === id ? s.trial.number : `#${id}`);
  const explore = createExploration(s, { signal, say, numberOf });
  const el = h("section", { class: "panel live-run", hook: "live-run", "aria-labelledby": "live-run-title" },
    h("h2", { id: "live-run-title" }, "Personalization"), body, labelsDone);
  const boardBody = h("div", { hook: "live-scoreboard-body" });
  const board = h("section", { class: "panel live-scoreboard-panel", hook: "live-scoreboard-panel",
    "aria-labelledby": "live-scoreboard-title", hidden: true },
  h("h2", { id: "live-scoreboard-title" }, "Scoreboard: approved vs candidate"), boardBody);

  /** The session the page is in: its trial's, else the device's open session of the subject. */
  async function findSession() {
    if (s.trial) return s.trial.session_id;
    const { subjectId, deviceId } = setup.selection();
    if (!subjectId || !deviceId) return null;
    const open = await api.get("/sessions", { device_id: deviceId, open: true, limit: 1000 }, { signal });
    const mine = open.find((x) => x.device_id === deviceId && x.subject_id === subjectId && !x.ended_at);
    return mine ? mine.id : null;
  }

  async function loadNumbers() {
    if (!r.sessionId) return;
    const visit = await api.get(`/sessions/${r.sessionId}`, {}, { signal });
    r.numbers = new Map((visit.trials || []).map((t) => [t.id, t.number]));
  }

  /** Find the session and its newest run again (after a trial, subject or device change). */
  async function refresh() {
    const lookup = ++r.lookup;
    try {
      const sessionId = await findSession();
      if (lookup !== r.lookup) return;
      r.sessionId = sessionId;
      const runs = sessionId ? await listRuns(sessionId, { signal }) : [];
      if (lookup !== r.lookup) return;
      await loadNumbers();
      show(runs[0] || null);
    } catch (err) {
      if (err.name === "AbortError" || r.closed) return;
      replace(body, message(`The session's personalization run could not be loaded: ${err.message}`));
    }
  }

  function show(run) {
    const changed = signature(run) !== r.seen;
    const same = JSON.stringify([r.sessionId, run]) === r.shown;
    r.run = run;
    r.seen = signature(run);
    r.shown = JSON.stringify([r.sessionId, run]);
    if (!same) render(); // (an unchanged run is not redrawn: that would take the focus from Stop)
    explore.show(r.sessionId, run);
    if (changed) void refetchBoard();
    schedulePoll();
  }

  function schedulePoll() {
    clearTimeout(r.timer);
    if (r.closed || !r.run || r.run.status !== "active") return;
    r.timer = setTimeout(() => void poll(), POLL_MS);
  }

  async function poll() {
    const run = r.run;
    if (!run || r.closed) return;
    try {
      const fresh = await getRun(run.id, { signal });
      if (r.run !== run) return;
      if (fresh.steps.some((st) => st.trial_ids.some((id) => !r.numbers.has(id)))) await loadNumbers();
      show(fresh);
    } catch (err) {
      if (err.name === "AbortError" || r.closed) return;
      schedulePoll(); // the status strip says when the server is unreachable
    }
  }

  /** Refetch the scoreboard; calls while one is in flight coalesce into one more. */
  async function refetchBoard() {
    if (!r.run) { board.hidden = true; return; }
    if (r.boardBusy) { r.boardAgain = true; return; }
    r.boardBusy = true;
    const run = r.run;
    try {
      const scores = await getScoreboard(run.id, { signal });
      if (r.run && r.run.id === run.id) {
        const details = boardBody.querySelector("details");
        const view = scoreboardView(scores, "live-scoreboard", { earlier: earlierNames(r.run) });
        if (details && !details.open) view.querySelector("details").open = false; // as the person left it
        replace(boardBody, view);
        board.hidden = false;
      }
    } catch (err) {
      if (err.name !== "AbortError" && !r.closed) {
        replace(boardBody, message(`The scoreboard could not be loaded: ${err.message}`));
        board.hidden = false;
      }
    } finally {
      r.boardBusy = false;
      if (r.boardAgain && !r.closed) { r.boardAgain = false; void refetchBoard(); }
    }
  }

  function render() {
    el.dataset.runId = r.run ? String(r.run.id) : "";
    el.dataset.status = r.run ? r.run.status : "none";
    const parts = [];
    if (!r.sessionId) {
      parts.push(h("p", { class: "muted", hook: "live-run-none" }, "A run belongs to the session, "
        + "which opens with the first trial: choose the subject and the device and start a trial."));
    } else if (r.run) {
      parts.push(runView(r.run));
    }
    parts.push(explore.el); // (the same element each time: it keeps its grants and its state)
    if (r.sessionId && (!r.run || r.run.status !== "active")) {
      parts.push(clinician()
        ? runForm(r.sessionId, { signal, onStarted: (run) => { say(`Personalization run ${run.id} started.`); show(run); } })
        : h("p", { class: "muted", hook: "live-run-observer" }, r.run ? "A clinician can start another run."
          : "No personalization run in this session: a clinician starts one here."));
    }
    replace(body, parts);
    renderLabelsDone();
  }

  function runView(run) {
    const stop = clinician() && run.status === "active"
      ? h("button", { type: "button", class: "danger", hook: "live-run-stop", onclick: (e) => void stopRun(e.currentTarget) },
        "Stop the run") : null;
    return h("div", { class: "live-run-view" },
      h("p", {}, h("a", { href: `#/runs/${run.id}`, hook: "live-run-link" }, `Run ${run.id}`),
        ` · ${methodShort(run.method)} · ${pairsText(run.pairs)} · started by ${run.created_by_email || "?"} `
        + `${when(run.created_at)} `, h("span", { hook: "live-run-status" }, runBadge(run))),
      h("p", { class: "live-run-waiting", hook: "live-run-waiting", role: "status" }, run.waiting_for),
      h("p", { class: "small muted", hook: "live-run-evaluations" }, `Evaluations: ${evaluationsText(run)}`),
      run.candidate ? h("p", { hook: "live-run-candidate", dataset: { setId: String(run.candidate.set_id) } },
        h("strong", {}, `Candidate v${run.candidate.version} (step ${run.candidate.step})`),
        run.status === "active" ? " — its band is under the device's, its score below; " : " — ",
        h("a", { href: `#/runs/${run.id}`, hook: "live-run-candidate-link" },
          clinician() ? "review and sign it on the run page" : "see it on the run page")) : null,
      run.steps.length ? stepsTable(run) : h("p", { class: "muted small", hook: "live-run-no-steps" },
        "No step yet: the first comes when a trial is stopped and its labels are done."),
      stop ? h("div", { class: "row" }, stop) : null);
  }

  function stepsTable(run) {
    return table([
      { label: "Step", value: (st) => String(st.number), num: true },
      { label: "Trained on", value: (st) => trialsText(st.trial_ids, numberOf) },
      { label: "Candidate: changed", value: (st) => (st.set_id ? changedList(st.changed, "live-run-changed")
        : h("span", { class: "muted" }, st.reason || "no candidate yet")) },
      { label: "Job", value: stepJob },
    ], [...run.steps].reverse(), { hookName: "live-run-steps", caption: "Newest first.",
      rowHook: (st) => ({ step: String(st.number), jobStatus: st.job_status || "" }) });
  }

  async function stopRun(button) {
    const run = r.run;
    try {
      const stopped = await busy(button, "Stopping…", () => api.post(`/personalization-runs/${run.id}/stop`,
        undefined, { signal }));
      say(`Run ${run.id} stopped.`);
      show(stopped);
    } catch (err) {
      if (err.name === "AbortError") return;
      replace(body, message(`The run could not stop: ${err.message}`), runView(run));
      if (err.status === 409) void refresh();
    }
  }

  /** "Labels done" for the page's stopped trial (anyone who labels), or when it was said. */
  function renderLabelsDone() {
    const trial = s.trial;
    if (!trial || trial.status === "recording") { replace(labelsDone); return; }
    if (trial.labels_done_at) {
      replace(labelsDone, h("p", { class: "small", hook: "live-labels-done-at", dataset: { trialId: String(trial.id) } },
        `Labels of trial ${trial.number} done ${when(trial.labels_done_at)}`
        + (r.run && r.run.status === "active" ? ": the run's next step trains on them." : ".")));
      return;
    }
    const button = h("button", { type: "button", class: "primary", hook: "live-labels-done",
      dataset: { trialId: String(trial.id) } }, `Labels done for trial ${trial.number}`);
    button.addEventListener("click", () => void labelsDoneNow(trial, button));
    const quiet = r.run && r.run.status === "active"
      ? ` Without it, the trial counts as done after ${r.run.quiet_s} s without a label change.` : "";
    replace(labelsDone, h("div", { class: "row" }, button,
      h("span", { class: "small muted" }, `Say when every transition of trial ${trial.number} is `
        + `labelled: the run's next step then trains on it.${quiet}`)));
  }

  async function labelsDoneNow(trial, button) {
    try {
      const updated = await busy(button, "Saving…", () => api.post(`/trials/${trial.id}/labels-done`,
        undefined, { signal }));
      if (s.trial && s.trial.id === updated.id) s.trial = updated;
      say(`Labels of trial ${updated.number} are done.`);
      renderLabelsDone();
      if (r.run) void poll();
    } catch (err) {
      if (err.name !== "AbortError") {
        replace(labelsDone, message(`Could not mark the labels done: ${err.message}`));
        setTimeout(renderLabelsDone, 4000);
      }
    }
  }

  let known = null; // [trial id, status, session id] the panel last looked up
  return {
    el, board, refresh, banner: explore.banner,
    /** The page's trial changed (entered, stopped; the socket's hello): look the session up again if it moved. */
    trialChanged() {
      explore.refresh(); // (a trial's start binds a pending grant, its stop ends it)
      const now = s.trial ? [s.trial.id, s.trial.status, s.trial.session_id].join() : "";
      if (now === known) return;
      const sessionMoved = !s.trial || s.trial.session_id !== r.sessionId;
      known = now;
      if (sessionMoved) void refresh();
      else { renderLabelsDone(); if (r.run) void poll(); }
    },
    /** The live socket said the run's scoreboard changed. */
    scoreboardChanged(runId) {
      if (r.run && (runId === undefined || runId === r.run.id)) void refetchBoard();
    },
    destroy() {
      r.closed = true;
      clearTimeout(r.timer);
      explore.destroy();
    },
  };
}
