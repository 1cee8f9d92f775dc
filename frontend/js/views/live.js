// Live session: the observer's page while the subject walks. Choose subject and device,
// start/stop a trial, watch θ and the device's detected mode arrive over the WebSocket, and
// label the subject's real mode changes with four large buttons (keys W S A D).
// This module assembles the page and runs the trial flow (start, resume, stop); the parts are
// in js/live/: status.js (the status strip: connection, device, clock, outbox), stream.js
// (WebSocket → θ plot), labels.js (mode buttons, latency, label list, undo/edit, keyboard).
// They share the page state `s` below.

import * as api from "../api.js";
import { badge, field, h, replace, when } from "../dom.js";
import { message, readStored, recording, writeStored } from "../live/common.js";
import { createLabels } from "../live/labels.js";
import { createStatus } from "../live/status.js";
import { createStream } from "../live/stream.js";
import * as outbox from "../outbox.js";

const DEFAULT_LATENCY_S = 0.25;

export async function render(main, ctx) {
  const { signal } = ctx;
  const [me, subjects, devices] = await Promise.all([
    api.me().catch(() => ctx.user),
    api.get("/subjects", { limit: 1000 }, { signal }),
    api.get("/devices", {}, { signal }),
  ]);
  const s = {
    user: me || ctx.user, subjects, devices,
    latencyS: Number.isFinite(me && me.reaction_latency_s) ? me.reaction_latency_s : DEFAULT_LATENCY_S,
    clock: null, clockError: null, clockBusy: false,
    trial: null, subjectId: null, deviceId: null,
    serverLabels: new Map(), ws: null, wsState: "idle", wsTries: 0, wsTimer: null,
    wsProblem: null, apiOk: true, apiProblem: null, chunks: 0, closed: false,
  };
  const codeOf = (id) => (subjects.find((x) => x.id === id) || {}).code || `subject ${id}`;

  // ---- elements -------------------------------------------------------------------------
  const subjectSelect = h("select", { hook: "live-subject", name: "subject" },
    h("option", { value: "" }, "Choose a subject…"),
    subjects.map((x) => h("option", { value: String(x.id) }, x.code)));
  const deviceSelect = h("select", { hook: "live-device", name: "device" },
    h("option", { value: "" }, "Choose a device…"),
    devices.map((x) => h("option", { value: String(x.id) }, `${x.serial} (${x.exo_model})`)));
  const startButton = h("button", { type: "submit", class: "primary big", hook: "live-start" },
    "Start trial");
  const stopButton = h("button", { type: "button", class: "danger big", hook: "live-stop",
    hidden: true }, "Stop trial");
  const trialInfo = h("p", { class: "live-trial muted", hook: "live-trial" },
    "No trial running. Choose the subject and the device they wear, then start a trial.");
  const notice = h("div", { class: "live-notice", hook: "live-notice" });
  const announce = h("p", { class: "sr-only", hook: "live-announce", "aria-live": "polite" });
  const say = (text) => { announce.textContent = text; };

  const status = createStatus(s, { signal });
  const stream = createStream(s, { signal, status, onTrial: () => renderTrial(),
    onStopped: (trial) => trialStopped(trial), onLabels: () => labels.render(), setNotice });
  const labels = createLabels(s, { signal, plot: stream.plot, status, say, setUser: ctx.setUser });

  replace(main, h("section", { class: "live" },
    status.el,
    h("h1", {}, "Live session"),
    h("form", { class: "panel live-setup", hook: "live-setup", "aria-label": "Trial",
      onsubmit: (event) => { event.preventDefault(); void startTrial(); } },
    h("div", { class: "row" }, field("Subject", subjectSelect), field("Device", deviceSelect),
      startButton, stopButton),
    trialInfo),
    notice,
    h("div", { class: "live-grid" }, stream.panel, labels.act),
    labels.list,
    announce));

  // ---- trial flow -------------------------------------------------------------------------
  function selection() {
    return { subjectId: Number(subjectSelect.value) || null, deviceId: Number(deviceSelect.value) || null };
  }

  function setNotice(...children) {
    replace(notice, children);
  }

  async function startTrial() {
    const { subjectId, deviceId } = selection();
    setNotice();
    if (!subjectId || !deviceId) {
      setNotice(message("Choose the subject and the device they wear first.", "info"));
      return;
    }
    startButton.disabled = true;
    startButton.textContent = "Starting…";
    try {
      const found = await api.get("/sessions", { device_id: deviceId, open: true, limit: 1000 }, { signal });
      // (the filters are applied here too, so an older server that ignores them is safe)
      const open = found.filter((x) => x.device_id === deviceId && !x.ended_at);
      const mine = open.find((x) => x.subject_id === subjectId);
      const other = open.find((x) => x.subject_id !== subjectId);
      let sessionId;
      if (mine) {
        sessionId = mine.id;
        const visit = await api.get(`/sessions/${mine.id}`, {}, { signal });
        const running = (visit.trials || []).filter((t) => t.status === "recording").pop();
        if (running) {
          offerRunning(running, mine.id, subjectId, deviceId);
          return;
        }
      } else if (other) {
        offerToEnd(other, subjectId, deviceId);
        return;
      } else {
        const created = await api.post("/sessions", { subject_id: subjectId, device_id: deviceId }, { signal });
        sessionId = created.id;
      }
      await startInSession(sessionId, subjectId, deviceId);
    } catch (err) {
      if (err.name === "AbortError") return;
      setNotice(message(`The trial could not start: ${err.message}`));
    } finally {
      startButton.textContent = "Start trial";
      renderTrial();
    }
  }

  function offerToEnd(other, subjectId, deviceId) {
    const serial = (status.deviceOf(deviceId) || {}).serial || `device ${deviceId}`;
    const end = h("button", { type: "button", class: "danger", hook: "live-end-session" },
      `End session ${other.id} and start`);
    const cancel = h("button", { type: "button", hook: "live-end-cancel", onclick: () => setNotice() }, "Cancel");
    end.addEventListener("click", async () => {
      end.disabled = true;
      try {
        await api.post(`/sessions/${other.id}/end`, undefined, { signal });
        const created = await api.post("/sessions", { subject_id: subjectId, device_id: deviceId }, { signal });
        setNotice();
        await startInSession(created.id, subjectId, deviceId);
      } catch (err) {
        if (err.name === "AbortError") return;
        setNotice(message(err.message));
      } finally {
        end.disabled = false;
        renderTrial();
      }
    });
    setNotice(h("div", { class: "banner info live-message", hook: "live-conflict", role: "alert" },
      h("span", {}, `${serial} is in session ${other.id} of subject ${other.subject_code || codeOf(other.subject_id)}, `
        + `open since ${when(other.started_at)}. A device is worn by one subject at a time: end that `
        + `session to start a trial for ${codeOf(subjectId)}.`),
      h("span", { class: "row" }, end, cancel)));
  }

  function offerRunning(brief, sessionId, subjectId, deviceId) {
    const resume = h("button", { type: "button", class: "primary", hook: "live-resume" },
      `Continue trial ${brief.number}`);
    const fresh = h("button", { type: "button", hook: "live-stop-and-start" },
      `Stop trial ${brief.number} and start a new one`);
    resume.addEventListener("click", async () => {
      try {
        const trial = await api.get(`/trials/${brief.id}`, {}, { signal });
        writeStored({ trial_id: trial.id, session_id: sessionId, subject_id: subjectId, device_id: deviceId });
        setNotice();
        enterTrial(trial, subjectId, deviceId);
      } catch (err) {
        if (err.name !== "AbortError") setNotice(message(err.message));
      }
    });
    fresh.addEventListener("click", async () => {
      fresh.disabled = true;
      try {
        await api.post(`/trials/${brief.id}/stop`, undefined, { signal });
        setNotice();
        await startInSession(sessionId, subjectId, deviceId);
      } catch (err) {
        if (err.name !== "AbortError") setNotice(message(err.message));
      } finally {
        fresh.disabled = false;
        renderTrial();
      }
    });
    setNotice(h("div", { class: "banner info live-message", hook: "live-running", role: "alert" },
      h("span", {}, `Trial ${brief.number} of this session is still recording (started elsewhere, `
        + "or this browser forgot it)."), h("span", { class: "row" }, resume, fresh)));
  }

  async function startInSession(sessionId, subjectId, deviceId) {
    const trial = await api.post(`/sessions/${sessionId}/trials`, undefined, { signal });
    writeStored({ trial_id: trial.id, session_id: sessionId, subject_id: subjectId, device_id: deviceId });
    enterTrial(trial, subjectId, deviceId);
    say(`Trial ${trial.number} started.`);
  }

  function enterTrial(trial, subjectId, deviceId) {
    s.trial = trial;
    s.subjectId = subjectId;
    s.deviceId = deviceId;
    subjectSelect.value = String(subjectId);
    deviceSelect.value = String(deviceId);
    s.serverLabels = new Map();
    s.chunks = 0;
    stream.reset(trial);
    renderTrial();
    status.renderDevice();
    labels.render();
    stream.connect();
  }

  async function stopTrial() {
    const trial = s.trial;
    if (!trial) return;
    stopButton.disabled = true;
    stopButton.textContent = "Stopping…";
    try {
      const stopped = await api.post(`/trials/${trial.id}/stop`, undefined, { signal });
      trialStopped(stopped);
    } catch (err) {
      if (err.name !== "AbortError") setNotice(message(`The trial could not stop: ${err.message}`));
    } finally {
      stopButton.disabled = false;
      stopButton.textContent = "Stop trial";
      renderTrial();
    }
  }
  stopButton.addEventListener("click", () => void stopTrial());

  function trialStopped(trial) {
    s.trial = trial;
    writeStored(null);
    stream.close("stopped");
    setNotice(message(`Trial ${trial.number} stopped.`, "ok",
      h("a", { href: `#/trials/${trial.id}`, class: "button", hook: "live-review-link" },
        `Review trial ${trial.number}`)));
    say(`Trial ${trial.number} stopped.`);
    renderTrial();
  }

  function renderTrial() {
    const rec = recording(s);
    subjectSelect.disabled = rec;
    deviceSelect.disabled = rec;
    startButton.hidden = rec;
    startButton.disabled = false;
    stopButton.hidden = !rec;
    labels.setRecording(rec);
    renderTrialInfo();
  }

  function renderTrialInfo() {
    if (!s.trial) return;
    const rec = recording(s);
    const t = s.trial;
    const device = status.deviceOf(s.deviceId);
    const startedS = Date.parse(t.started_at) / 1000;
    const nowS = Date.now() / 1000 + (s.clock ? s.clock.offset_s : 0);
    const until = t.stopped_at ? Date.parse(t.stopped_at) / 1000 : nowS;
    const elapsed = Math.max(0, until - startedS);
    const mmss = `${Math.floor(elapsed / 60)}:${String(Math.floor(elapsed % 60)).padStart(2, "0")}`;
    replace(trialInfo, h("strong", {}, `Trial ${t.number}`), ` (id ${t.id}) · ${codeOf(s.subjectId)} on `
      + `${device ? device.serial : "?"} · `, badge(rec ? "recording" : t.status, rec ? "ok" : "neutral"),
    ` · ${rec ? "since" : "started"} ${when(t.started_at)} · ${mmss} · ${s.chunks} chunks received`);
    trialInfo.dataset.trialId = String(t.id);
    trialInfo.dataset.status = t.status;
  }

  // ---- start ------------------------------------------------------------------------------
  deviceSelect.addEventListener("change", () => { s.deviceId = Number(deviceSelect.value) || null; status.renderDevice(); });
  if (ctx.query.subject) subjectSelect.value = String(ctx.query.subject);
  if (ctx.query.device) deviceSelect.value = String(ctx.query.device);
  s.deviceId = Number(deviceSelect.value) || null;
  status.renderConnection();
  status.renderDevice();
  status.renderClock();
  renderTrial();
  labels.render();
  outbox.start(s.user);
  status.start();
  const tick = setInterval(() => { renderTrialInfo(); status.renderOutbox(); }, 1000);
  const cleanup = () => {
    s.closed = true;
    stream.close("stopped");
    status.stop();
    clearInterval(tick);
    labels.destroy();
    stream.destroy();
  };

  const stored = readStored();
  if (stored && stored.trial_id) {
    try {
      const trial = await api.get(`/trials/${stored.trial_id}`, {}, { signal });
      if (trial.status === "recording") {
        enterTrial(trial, stored.subject_id, stored.device_id);
        say(`Back in trial ${trial.number}, still recording.`);
      } else {
        writeStored(null);
        setNotice(message(`Trial ${trial.number} (id ${trial.id}) is ${trial.status}.`, "info",
          h("a", { href: `#/trials/${trial.id}`, class: "button", hook: "live-review-link" },
            `Review trial ${trial.number}`)));
      }
    } catch (err) {
      if (err.name === "AbortError") {
        cleanup();  // left while reopening: the router never gets this view's cleanup
        throw err;
      }
      if (err.status === 404) writeStored(null);
      else setNotice(message(`The running trial could not be reopened: ${err.message}`));
    }
  }

  return cleanup;
}
