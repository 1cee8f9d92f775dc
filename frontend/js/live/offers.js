// The two questions the live page asks before it starts a trial: the device is in another
// subject's open session (end it and start?), or a trial of this session is still recording
// (continue it, or stop it and start a new one?). `flow` is the trial flow of js/live/trial.js.

import * as api from "../api.js";
import { h, when } from "../dom.js";
import { message, writeStored } from "./common.js";

/** Another subject's session holds the device: offer to end it and start, or cancel. */
export function offerToEnd(flow, other, subjectId, deviceId) {
  const { signal, setNotice } = flow;
  const serial = (flow.status.deviceOf(deviceId) || {}).serial || `device ${deviceId}`;
  const end = h("button", { type: "button", class: "danger", hook: "live-end-session" },
    `End session ${other.id} and start`);
  const cancel = h("button", { type: "button", hook: "live-end-cancel", onclick: () => setNotice() }, "Cancel");
  end.addEventListener("click", async () => {
    end.disabled = true;
    try {
      await api.post(`/sessions/${other.id}/end`, undefined, { signal });
      const created = await api.post("/sessions", { subject_id: subjectId, device_id: deviceId }, { signal });
      setNotice();
      await flow.startInSession(created.id, subjectId, deviceId);
    } catch (err) {
      if (err.name === "AbortError") return;
      setNotice(message(err.message));
    } finally {
      end.disabled = false;
      flow.renderTrial();
    }
  });
  const codeOf = flow.setup.codeOf;
  setNotice(h("div", { class: "banner info live-message", hook: "live-conflict", role: "alert" },
    h("span", {}, `${serial} is in session ${other.id} of subject ${other.subject_code || codeOf(other.subject_id)}, `
      + `open since ${when(other.started_at)}. A device is worn by one subject at a time: end that `
      + `session to start a trial for ${codeOf(subjectId)}.`),
    h("span", { class: "row" }, end, cancel)));
}

/** A trial of this session still records: offer to continue it, or stop it and start anew. */
export function offerRunning(flow, brief, sessionId, subjectId, deviceId) {
  const { signal, setNotice } = flow;
  const resume = h("button", { type: "button", class: "primary", hook: "live-resume" },
    `Continue trial ${brief.number}`);
  const fresh = h("button", { type: "button", hook: "live-stop-and-start" },
    `Stop trial ${brief.number} and start a new one`);
  resume.addEventListener("click", async () => {
    try {
      const trial = await api.get(`/trials/${brief.id}`, {}, { signal });
      writeStored({ trial_id: trial.id, session_id: sessionId, subject_id: subjectId, device_id: deviceId });
      setNotice();
      flow.enterTrial(trial, subjectId, deviceId);
    } catch (err) {
      if (err.name !== "AbortError") setNotice(message(err.message));
    }
  });
  fresh.addEventListener("click", async () => {
    fresh.disabled = true;
    try {
      await api.post(`/trials/${brief.id}/stop`, undefined, { signal });
      setNotice();
      await flow.startInSession(sessionId, subjectId, deviceId);
    } catch (err) {
      if (err.name !== "AbortError") setNotice(message(err.message));
    } finally {
      fresh.disabled = false;
      flow.renderTrial();
    }
  });
  setNotice(h("div", { class: "banner info live-message", hook: "live-running", role: "alert" },
    h("span", {}, `Trial ${brief.number} of this session is still recording (started elsewhere, `
      + "or this browser forgot it)."), h("span", { class: "row" }, resume, fresh)));
}
