// The live page's trial flow: start a trial (in the device's open session of the subject, or a
// new one), offer to end another subject's session or to continue a trial still recording, stop
// the trial, and reopen the one this browser was recording before a reload (the two offers are
// in js/live/offers.js). It drives the trial form (js/live/setup.js), the stream (stream.js) and
// the labels (labels.js) on the page state `s`.

import * as api from "../api.js";
import { h } from "../dom.js";
import { message, readStored, recording, writeStored } from "./common.js";
import { offerRunning, offerToEnd } from "./offers.js";

const reviewLink = (trial) => h("a", { href: `#/trials/${trial.id}`, class: "button", hook: "live-review-link" },
  `Review trial ${trial.number}`);

/** The trial flow; `parts` is {setup, status, stream, labels, run}, setNotice(...nodes) and say(text). */
export function createTrialFlow(s, { signal, parts, setNotice, say }) {
  const { setup, status } = parts;

  /** Start a trial for the chosen subject and device, unless the device's sessions say wait. */
  async function startTrial() {
    const { subjectId, deviceId } = setup.selection();
    setNotice();
    if (!subjectId || !deviceId) {
      setNotice(message("Choose the subject and the device they wear first.", "info"));
      return;
    }
    const button = setup.startButton;
    button.disabled = true;
    button.textContent = "Starting…";
    try {
      const sessionId = await sessionFor(subjectId, deviceId);
      if (sessionId !== null) await startInSession(sessionId, subjectId, deviceId);
    } catch (err) {
      if (err.name === "AbortError") return;
      setNotice(message(`The trial could not start: ${err.message}`));
    } finally {
      button.textContent = "Start trial";
      renderTrial();
    }
  }

  /**
   * The session to start the trial in: the device's open session of this subject, or a new one.
   * Null when the person must decide first (a trial still recording, another subject's session).
   */
  async function sessionFor(subjectId, deviceId) {
    const found = await api.get("/sessions", { device_id: deviceId, open: true, limit: 1000 }, { signal });
    // (the filters are applied here too, so an older server that ignores them is safe)
    const open = found.filter((x) => x.device_id === deviceId && !x.ended_at);
    const mine = open.find((x) => x.subject_id === subjectId);
    const other = open.find((x) => x.subject_id !== subjectId);
    if (mine) {
      const visit = await api.get(`/sessions/${mine.id}`, {}, { signal });
      const running = (visit.trials || []).filter((t) => t.status === "recording").pop();
      if (!running) return mine.id;
      offerRunning(flow, running, mine.id, subjectId, deviceId);
      return null;
    }
    if (s.user && s.user.role === "observer") {
      // Binding a device to a subject is a clinician's call (the device runs that subject's
      // approved thresholds): the server refuses it, so say so before anything is ended.
      needsClinician(subjectId, deviceId);
      return null;
    }
    if (other) {
      offerToEnd(flow, other, subjectId, deviceId);
      return null;
    }
    const created = await api.post("/sessions", { subject_id: subjectId, device_id: deviceId }, { signal });
    return created.id;
  }

  function needsClinician(subjectId, deviceId) {
    const serial = (status.deviceOf(deviceId) || {}).serial || `device ${deviceId}`;
    setNotice(h("div", { class: "banner info live-message", hook: "live-needs-clinician", role: "alert" },
      `${serial} has no open session of ${setup.codeOf(subjectId)}. Only a clinician may put a device `
      + `on a subject (the device then runs that subject's approved thresholds): ask a clinician to `
      + `open the session, then start the trial here.`));
  }

  async function startInSession(sessionId, subjectId, deviceId) {
    const trial = await api.post(`/sessions/${sessionId}/trials`, undefined, { signal });
    writeStored({ trial_id: trial.id, session_id: sessionId, subject_id: subjectId, device_id: deviceId });
    enterTrial(trial, subjectId, deviceId);
    say(`Trial ${trial.number} started.`);
  }

  /** Make `trial` the page's trial: fresh labels and plot, and connect its stream. */
  function enterTrial(trial, subjectId, deviceId) {
    s.trial = trial;
    s.subjectId = subjectId;
    s.deviceId = deviceId;
    setup.choose(subjectId, deviceId);
    s.serverLabels = new Map();
    s.chunks = 0;
    parts.stream.reset(trial);
    renderTrial();
    status.renderDevice();
    parts.labels.render();
    parts.stream.connect();
  }

  async function stopTrial() {
    const trial = s.trial;
    if (!trial) return;
    const button = setup.stopButton;
    button.disabled = true;
    button.textContent = "Stopping…";
    try {
      const stopped = await api.post(`/trials/${trial.id}/stop`, undefined, { signal });
      trialStopped(stopped);
    } catch (err) {
      if (err.name !== "AbortError") setNotice(message(`The trial could not stop: ${err.message}`));
    } finally {
      button.disabled = false;
      button.textContent = "Stop trial";
      renderTrial();
    }
  }
  setup.stopButton.addEventListener("click", () => void stopTrial());

  function trialStopped(trial) {
    s.trial = trial;
    writeStored(null);
    parts.stream.close("stopped");
    setNotice(message(`Trial ${trial.number} stopped.`, "ok", reviewLink(trial)));
    say(`Trial ${trial.number} stopped.`);
    renderTrial();
  }

  function renderTrial() {
    setup.render();
    parts.labels.setRecording(recording(s));
    parts.run.trialChanged();
  }

  /** After a reload: back into the trial this browser was recording, or say how it ended. */
  async function reopenStored() {
    const stored = readStored();
    if (!stored || !stored.trial_id) return;
    try {
      const trial = await api.get(`/trials/${stored.trial_id}`, {}, { signal });
      if (trial.status === "recording") {
        enterTrial(trial, stored.subject_id, stored.device_id);
        say(`Back in trial ${trial.number}, still recording.`);
      } else {
        writeStored(null);
        setNotice(message(`Trial ${trial.number} (id ${trial.id}) is ${trial.status}.`, "info",
          reviewLink(trial)));
      }
    } catch (err) {
      if (err.name === "AbortError") throw err;
      if (err.status === 404) writeStored(null);
      else setNotice(message(`The running trial could not be reopened: ${err.message}`));
    }
  }

  // What the offers (js/live/offers.js) need to act on the person's choice.
  const flow = { signal, setup, status, setNotice, startInSession, enterTrial, renderTrial,
    startTrial, trialStopped, reopenStored };
  return flow;
}
