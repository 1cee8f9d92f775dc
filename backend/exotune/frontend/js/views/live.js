// Live session: the observer's page while the subject walks. Choose subject and device,
// start/stop a trial, watch θ and the device's detected mode arrive over the WebSocket, and
// label the subject's real mode changes with four large buttons (keys W S A D). Each press is
// stamped in server time (clock offset measured at load) with the observer's reaction latency
// as correction, kept in the outbox (store.js) until the server has it, and listed with undo
// (Backspace / Ctrl+Z) and edit.

import * as api from "../api.js";
import { createLivePlot } from "../charts/live.js";
import { MODES, ago, badge, field, h, modeChip, replace, showError, when } from "../dom.js";
import * as outbox from "../store.js";

const TRIAL_KEY = "exotune.live.trial.v1";
const DEVICE_POLL_MS = 4000;
const CLOCK_REFRESH_MS = 5 * 60 * 1000;
const SAMPLES_MAX_POINTS = 12000;
const DEFAULT_LATENCY_S = 0.25;
const NUDGE_S = 0.1;
const REFETCH_RETRY_MS = 3000;
const KEY_MODES = { w: "walk", s: "sit", a: "stair_ascent", d: "stair_descent" };
const WS_BACKOFF_S = [0.5, 1, 2, 4, 8, 10];

function readStored() {
  try { return JSON.parse(window.localStorage.getItem(TRIAL_KEY) || "null"); } catch { return null; }
}
function writeStored(value) {
  try {
    if (value) window.localStorage.setItem(TRIAL_KEY, JSON.stringify(value));
    else window.localStorage.removeItem(TRIAL_KEY);
  } catch { /* the outbox reports storage trouble */ }
}
const secs = (value, digits = 2) => `${value.toFixed(digits)} s`;
const signed = (value, digits = 3) => {
  const rounded = Number(value.toFixed(digits));
  return `${rounded >= 0 ? "+" : "−"}${Math.abs(rounded).toFixed(digits)} s`;
};
const typing = (el) => el && (el.isContentEditable || ["INPUT", "SELECT", "TEXTAREA"].includes(el.tagName));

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
  const timers = [];
  const codeOf = (id) => (subjects.find((x) => x.id === id) || {}).code || `subject ${id}`;
  const deviceOf = (id) => s.devices.find((x) => x.id === id) || null;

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
  const wsStat = h("span", { hook: "live-status-ws" });
  const apiStat = h("span", { hook: "live-status-api" });
  const deviceStat = h("span", { hook: "live-status-device" });
  const clockStat = h("span", { hook: "live-status-clock" });
  const outboxStat = h("span", { hook: "live-status-outbox" });
  const clockButton = h("button", { type: "button", class: "small-button", hook: "live-clock-measure",
    onclick: () => measureClock() }, "Re-measure");
  const sendNow = h("button", { type: "button", class: "small-button", hook: "live-outbox-send",
    hidden: true, onclick: () => outbox.flush() }, "Send now");
  const announce = h("p", { class: "sr-only", hook: "live-announce", "aria-live": "polite" });
  const plotEl = h("div", { class: "live-plot", hook: "live-plot", role: "img",
    "aria-label": "Thigh angle θ over the last 30 seconds, with the device's detected mode "
      + "as a band below it and the labels as vertical lines." });
  const deviceMode = h("span", { hook: "live-device-mode" }, "—");
  const modeButtons = Object.entries(MODES).map(([mode, meta]) => {
    const button = h("button", { type: "button", class: `live-mode live-mode-${mode}`,
      hook: `live-mode-${mode}`, disabled: true, "aria-keyshortcuts": meta.key,
      dataset: { mode } },
    h("kbd", {}, meta.key), h("span", { class: `mode mode-${mode}` }, meta.label));
    let downAt = null;
    button.addEventListener("pointerdown", (event) => { downAt = event.timeStamp; });
    button.addEventListener("click", (event) => {
      const at = downAt !== null && event.timeStamp - downAt < 1500 ? downAt : event.timeStamp;
      downAt = null;
      press(mode, at);
    });
    return button;
  });
  const latencyInput = h("input", { type: "number", hook: "live-latency", min: "0", max: "2",
    step: "0.01", inputmode: "decimal", value: s.latencyS.toFixed(2), required: true });
  const latencyError = h("span", { class: "field-error", hook: "live-latency-error", role: "alert" });
  const latencyForm = h("form", { class: "live-latency", hook: "live-latency-form",
    "aria-label": "Reaction latency" },
  field("Your reaction latency (s)", latencyInput,
    "Subtracted from every press: the label's time is the press time minus this."),
  h("button", { type: "submit", hook: "live-latency-save" }, "Save"), latencyError);
  const modesHint = h("p", { class: "small muted", hook: "live-modes-hint" });
  const undoButton = h("button", { type: "button", hook: "live-undo", onclick: () => undo() },
    "Undo last label (Backspace)");
  const labelList = h("div", { class: "live-labels", hook: "live-labels" });

  replace(main, h("section", { class: "live" },
    h("div", { class: "live-status", hook: "live-status" },
      h("div", { class: "live-stat", hook: "live-status-connection" },
        h("span", { class: "live-stat-name" }, "Connection"), wsStat, apiStat),
      h("div", { class: "live-stat" }, h("span", { class: "live-stat-name" }, "Device"), deviceStat),
      h("div", { class: "live-stat" }, h("span", { class: "live-stat-name" }, "Clock"), clockStat,
        clockButton),
      h("div", { class: "live-stat" }, h("span", { class: "live-stat-name" }, "Labels"), outboxStat,
        sendNow)),
    h("h1", {}, "Live session"),
    h("form", { class: "panel live-setup", hook: "live-setup", "aria-label": "Trial",
      onsubmit: (event) => { event.preventDefault(); void startTrial(); } },
    h("div", { class: "row" }, field("Subject", subjectSelect), field("Device", deviceSelect),
      startButton, stopButton),
    trialInfo),
    notice,
    h("div", { class: "live-grid" },
      h("section", { class: "panel live-signal", "aria-label": "Live signal" },
        h("div", { class: "row live-signal-head" },
          h("h2", {}, "θ and the device's mode"),
          h("span", { class: "grow" }),
          h("span", { class: "small" }, "Device mode now: ", deviceMode)),
        plotEl,
        h("p", { class: "small muted live-legend" }, "Band: the device's own detected mode — ",
          Object.keys(MODES).map((m) => [modeChip(m), " "]),
          "Lines: your labels (dotted until the server has them).")),
      h("section", { class: "panel live-act", "aria-label": "Label the subject's mode" },
        h("h2", {}, "The subject is now…"),
        h("div", { class: "live-modes", hook: "live-modes" }, modeButtons),
        modesHint,
        latencyForm)),
    h("section", { class: "panel", "aria-label": "Labels of this trial" },
      h("div", { class: "row live-labels-head" }, h("h2", {}, "Labels of this trial"),
        h("span", { class: "grow" }), undoButton),
      labelList),
    announce));

  const plot = createLivePlot(plotEl, { onDrawn: recordDrawn });
  window.exotuneLive = { lastDrawnSeq: null, drawnAt: {}, receivedAt: {}, frameMs: [] };

  function recordDrawn(seqs, drawMs) {
    const at = performance.timeOrigin + performance.now();
    const live = window.exotuneLive;
    live.frameMs.push(drawMs);
    if (live.frameMs.length > 5000) live.frameMs.splice(0, 1000);
    for (const seq of seqs) {
      live.drawnAt[seq] = at;
      if (live.lastDrawnSeq === null || seq > live.lastDrawnSeq) live.lastDrawnSeq = seq;
    }
    plotEl.dataset.lastSeq = String(live.lastDrawnSeq);
    const current = plot.currentMode();
    replace(deviceMode, current ? modeChip(current) : "—");
  }

  const say = (text) => { announce.textContent = text; };

  // ---- status strip -----------------------------------------------------------------------
  function renderConnection() {
    const ws = {
      idle: ["no trial", "neutral"], connecting: ["live: connecting…", "warn"],
      open: ["live: receiving", "ok"], closed: ["live: reconnecting…", "bad"],
      stopped: ["live: closed", "neutral"],
    }[s.wsState] || ["live: ?", "neutral"];
    replace(wsStat, badge(ws[0], ws[1]));
    wsStat.title = s.wsProblem || "";
    wsStat.dataset.state = s.wsState;
    replace(apiStat, badge(s.apiOk ? "server: reachable" : "server: unreachable", s.apiOk ? "ok" : "bad"));
    apiStat.dataset.state = s.apiOk ? "ok" : "unreachable";
    apiStat.title = s.apiProblem || "";
  }

  function renderDevice() {
    const device = deviceOf(s.deviceId);
    if (!device) {
      replace(deviceStat, h("span", { class: "muted" }, "choose a device"));
      deviceStat.dataset.state = "none";
      return;
    }
    const applied = device.applied_version === null || device.applied_version === undefined
      ? "Table I defaults" : `thresholds v${device.applied_version}`;
    replace(deviceStat, h("strong", {}, device.serial), " ",
      badge(device.online ? "online" : "offline", device.online ? "ok" : "bad"), " ",
      h("span", { class: "small" }, `seen ${ago(device.last_seen_at)} · ${applied}`,
        device.in_sync ? "" : " (not yet the desired set)"),
      device.active_trial ? h("span", { class: "small" }, ` · recording trial ${device.active_trial.number}`) : null);
    deviceStat.dataset.state = device.online ? "online" : "offline";
  }

  function renderClock() {
    if (s.clock) {
      replace(clockStat, h("span", { class: "num" },
        `server ${signed(s.clock.offset_s)} ± ${secs(s.clock.rtt_s / 2, 3)}`));
      clockStat.title = `Server time minus this browser's time, measured ${when(new Date(
        s.clock.estimated_at * 1000).toISOString())}; ± is half the round trip.`;
      clockStat.dataset.offsetS = String(s.clock.offset_s);
      clockStat.dataset.rttS = String(s.clock.rtt_s);
    } else {
      replace(clockStat, s.clockBusy ? badge("measuring…", "neutral")
        : badge("not measured: presses use this browser's clock", "bad"));
      clockStat.title = s.clockError || "";
    }
  }

  function renderOutbox() {
    const st = outbox.status();
    const parts = [];
    if (st.failed) parts.push(badge(`${st.failed} refused`, "bad"));
    if (st.waiting) {
      const retry = st.nextAttemptAt ? `, retry in ${Math.max(0, Math.ceil((st.nextAttemptAt - Date.now()) / 1000))} s` : "";
      parts.push(badge(`${st.waiting} waiting to be sent${st.sending ? " (sending…)" : retry}`, "warn"));
    }
    if (!parts.length) parts.push(badge("all saved on the server", "ok"));
    if (st.storageProblem) parts.push(h("span", { class: "field-error" }, st.storageProblem));
    if (st.otherUsers) {
      parts.push(h("span", { class: "small muted" },
        `${st.otherUsers} of another account wait for it to log in here`));
    }
    if (st.paused) parts.push(h("span", { class: "field-error" }, "log in again to send them"));
    replace(outboxStat, parts);
    outboxStat.dataset.waiting = String(st.waiting);
    outboxStat.dataset.failed = String(st.failed);
    outboxStat.title = st.lastError || "";
    sendNow.hidden = !st.waiting;
  }

  // ---- clock, device poll ----------------------------------------------------------------
  async function measureClock() {
    if (s.clockBusy) return;
    s.clockBusy = true;
    renderClock();
    try {
      s.clock = await api.estimateClock(5);
      s.clockError = null;
    } catch (err) {
      s.clockError = err.message;
    } finally {
      s.clockBusy = false;
      renderClock();
    }
  }

  function reachable(ok, err) {
    s.apiOk = ok;
    s.apiProblem = ok ? null : err.message;
    renderConnection();
  }

  async function pollDevices() {
    try {
      s.devices = await api.get("/devices", {}, { signal });
      reachable(true);
    } catch (err) {
      if (err.name === "AbortError") return;
      if (err.status === 0) reachable(false, err);
    }
    renderDevice();
  }

  // ---- trial flow -------------------------------------------------------------------------
  function selection() {
    return { subjectId: Number(subjectSelect.value) || null, deviceId: Number(deviceSelect.value) || null };
  }

  function setNotice(...children) {
    replace(notice, children);
  }

  function message(text, kind = "error", ...actions) {
    return h("div", { class: `banner ${kind} live-message`, hook: "live-message", role: "alert" },
      h("span", {}, text), actions.length ? h("span", { class: "row" }, actions) : null);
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
    const serial = (deviceOf(deviceId) || {}).serial || `device ${deviceId}`;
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
    window.exotuneLive = { lastDrawnSeq: null, drawnAt: {}, receivedAt: {}, frameMs: [] };
    plot.reset(Date.parse(trial.started_at) / 1000);
    renderTrial();
    renderDevice();
    renderLabels();
    connect();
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
    closeSocket("stopped");
    setNotice(message(`Trial ${trial.number} stopped.`, "ok",
      h("a", { href: `#/trials/${trial.id}`, class: "button", hook: "live-review-link" },
        `Review trial ${trial.number}`)));
    say(`Trial ${trial.number} stopped.`);
    renderTrial();
  }

  const recording = () => s.trial && s.trial.status === "recording";

  function renderTrial() {
    const rec = recording();
    subjectSelect.disabled = rec;
    deviceSelect.disabled = rec;
    startButton.hidden = rec;
    startButton.disabled = false;
    stopButton.hidden = !rec;
    for (const b of modeButtons) b.disabled = !rec;
    modesHint.textContent = rec
      ? "Press when the subject's mode changes (keys W S A D; Backspace or Ctrl+Z undoes the last)."
      : "Start a trial to label: labels belong to a trial (the list below stays editable).";
    renderTrialInfo();
  }

  function renderTrialInfo() {
    if (!s.trial) return;
    const rec = recording();
    const t = s.trial;
    const device = deviceOf(s.deviceId);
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

  // ---- the WebSocket -------------------------------------------------------------------------
  function connect() {
    if (s.closed || !recording()) return;
    clearTimeout(s.wsTimer);
    const trialId = s.trial.id;
    let ws;
    try {
      ws = api.socket(`/trials/${trialId}/live`);
    } catch (err) {
      s.wsProblem = err.message;
      reconnectLater(false);
      return;
    }
    s.ws = ws;
    s.wsState = "connecting";
    renderConnection();
    ws.addEventListener("message", (event) => {
      let msg;
      try { msg = JSON.parse(event.data); } catch { return; }
      if (s.ws === ws) handle(msg);
    });
    ws.addEventListener("close", (event) => {
      if (s.ws !== ws) return;
      s.ws = null;
      if (s.closed || !recording()) return;
      if (event.code === 4401) { void api.me().catch(() => {}); return; }
      if (event.code === 4404 || event.code === 4403) {
        s.wsState = "stopped";
        s.wsProblem = event.code === 4404 ? `Trial ${trialId} does not exist (any more).`
          : "The server refused this page's connection (foreign origin).";
        if (event.code === 4404) writeStored(null);
        setNotice(message(s.wsProblem));
        renderConnection();
        return;
      }
      s.wsProblem = event.code === 1013 ? "The server dropped this page for being slow; catching up."
        : `Connection lost (code ${event.code}).`;
      reconnectLater(event.code === 1013);
    });
  }

  function reconnectLater(soon) {
    s.wsState = "closed";
    renderConnection();
    const delay = soon ? 0.2 : WS_BACKOFF_S[Math.min(s.wsTries, WS_BACKOFF_S.length - 1)];
    s.wsTries += 1;
    s.wsTimer = setTimeout(connect, delay * 1000 * (0.8 + 0.4 * Math.random()));
  }

  function closeSocket(state) {
    clearTimeout(s.wsTimer);
    const ws = s.ws;
    s.ws = null;
    s.wsState = state;
    if (ws && ws.readyState <= 1) ws.close(1000, "left");
    renderConnection();
  }

  function handle(msg) {
    if (msg.type === "hello") {
      s.wsState = "open";
      s.wsTries = 0;
      s.wsProblem = null;
      if (msg.trial) {
        s.trial = msg.trial;
        s.chunks = msg.trial.chunk_count || 0;
      }
      renderConnection();
      renderTrial();
      void refetch();
      if (msg.trial && msg.trial.status !== "recording") trialStopped(msg.trial);
    } else if (msg.type === "chunk") {
      window.exotuneLive.receivedAt[msg.seq] = performance.timeOrigin + performance.now();
      if (s.trial && msg.trial_id === s.trial.id && plot.addChunk(msg)) {
        s.chunks += 1;
      }
    } else if (msg.type === "label") {
      const label = msg.label;
      if (!label || !s.trial || label.trial_id !== s.trial.id) return;
      if (msg.action === "deleted" || label.deleted_at) s.serverLabels.delete(label.client_id);
      else s.serverLabels.set(label.client_id, label);
      renderLabels();
    } else if (msg.type === "trial") {
      if (msg.trial && s.trial && msg.trial.id === s.trial.id) {
        if (msg.trial.status !== "recording") trialStopped(msg.trial);
        else { s.trial = msg.trial; renderTrial(); }
      }
    }
  }

  /** After (re)connecting: the labels and the last part of the samples, to fill any gap. */
  async function refetch() {
    const trial = s.trial;
    if (!trial) return;
    try {
      const [labels, samples] = await Promise.all([
        api.get(`/trials/${trial.id}/labels`, {}, { signal }),
        api.get(`/trials/${trial.id}/samples`, { max_points: SAMPLES_MAX_POINTS }, { signal }),
      ]);
      if (s.trial !== trial && (!s.trial || s.trial.id !== trial.id)) return;
      s.serverLabels = new Map(labels.map((l) => [l.client_id, l]));
      plot.load(samples);
      reachable(true);
      renderLabels();
    } catch (err) {
      if (err.name === "AbortError" || s.closed) return;
      if (err.status === 0) reachable(false, err);
      else showError(err, "Could not load the trial's labels and samples");
      clearTimeout(s.refetchTimer);
      s.refetchTimer = setTimeout(() => void refetch(), REFETCH_RETRY_MS);
    }
  }

  // ---- labels -----------------------------------------------------------------------------
  function press(mode, eventTimeStamp) {
    if (!recording()) {
      say("Start a trial first: labels belong to a trial.");
      return;
    }
    // the event's own time (when the key or finger went down), on the Date.now() clock
    const browserMs = eventTimeStamp !== undefined
      ? Date.now() - (performance.now() - eventTimeStamp) : Date.now();
    const tS = browserMs / 1000 + (s.clock ? s.clock.offset_s : 0);
    const entry = outbox.addLabel({ trialId: s.trial.id, mode, tS, latencyCorrectionS: s.latencyS });
    const button = modeButtons.find((b) => b.dataset.mode === mode);
    button.classList.add("pressed");
    setTimeout(() => button.classList.remove("pressed"), 250);
    say(`${MODES[mode].label} at ${secs(tS - s.latencyS - Date.parse(s.trial.started_at) / 1000, 1)}.`);
    renderLabels();
    return entry;
  }

  const visibleLabels = () => (s.trial ? outbox.labelRows(s.trial.id, s.serverLabels) : []);

  const STATE_BADGE = { saved: ["saved", "ok"], pending: ["waiting to be sent", "warn"],
    sending: ["sending…", "neutral"], saving: ["saving change…", "warn"], failed: ["refused", "bad"] };

  function renderLabels() {
    renderOutbox();
    const rows = visibleLabels();
    plot.setLabels(rows.map((r) => ({ t_s: r.corrected_t_s, mode: r.mode, pending: r.state !== "saved" })));
    undoButton.disabled = rows.length === 0;
    const focused = document.activeElement && labelList.contains(document.activeElement)
      ? [document.activeElement.dataset.hook, document.activeElement.closest("[data-client-id]")?.dataset.clientId]
      : null;
    if (!s.trial) {
      replace(labelList, h("p", { class: "muted" }, "Labels appear here as you press the mode buttons."));
      return;
    }
    if (!rows.length) {
      replace(labelList, h("p", { class: "muted", hook: "live-labels-empty" },
        "No labels yet: press W, S, A or D (or the buttons) when the subject's mode changes."));
      return;
    }
    const startS = Date.parse(s.trial.started_at) / 1000;
    const rel = (t) => secs(t - startS);
    const lastTry = outbox.status().lastError;
    replace(labelList, h("table", { class: "data live-label-table" },
      h("caption", { class: "small muted" }, "Newest first. Time = press time minus the reaction "
        + "latency, in seconds since the trial started."),
      h("thead", {}, h("tr", {}, ["Mode", "Time", "Pressed", "Correction", "Status", "Change"].map((c) =>
        h("th", { scope: "col", class: ["Time", "Pressed", "Correction"].includes(c) ? "num" : null }, c)))),
      h("tbody", {}, rows.map((r, i) => {
        const [text, kind] = STATE_BADGE[r.state];
        const select = h("select", { hook: "live-label-mode-edit", "aria-label": `Mode of the label at ${rel(r.corrected_t_s)}` },
          Object.entries(MODES).map(([m, meta]) => h("option", { value: m, selected: m === r.mode },
            `${meta.key} · ${meta.label}`)));
        select.addEventListener("change", () => edit(r, { mode: select.value }));
        return h("tr", { dataset: { hook: "live-label", clientId: r.client_id, labelId: r.id ?? "",
          mode: r.mode, state: r.state, rawTS: String(r.pressed_t_s), correctedTS: String(r.corrected_t_s),
          latencyCorrectionS: String(r.latency_correction_s), index: String(rows.length - i) } },
        h("td", { hook: "live-label-mode" }, modeChip(r.mode)),
        h("td", { class: "num", hook: "live-label-corrected" }, rel(r.corrected_t_s)),
        h("td", { class: "num", hook: "live-label-raw" }, rel(r.pressed_t_s)),
        h("td", { class: "num", hook: "live-label-correction" }, `−${secs(r.latency_correction_s)}`),
        h("td", { hook: "live-label-state" }, badge(text, kind),
          r.error ? h("span", { class: "field-error" }, ` ${r.error} `) : null,
          r.state === "pending" && lastTry ? h("span", { class: "small muted live-label-why" },
            ` Last try: ${lastTry}`) : null,
          r.state === "failed" ? h("button", { type: "button", hook: "live-label-discard",
            onclick: () => { outbox.discard(r.client_id); renderLabels(); } }, "Discard") : null),
        h("td", { class: "live-label-actions" }, select,
          h("button", { type: "button", hook: "live-label-earlier", "aria-label": `0.1 s earlier`,
            onclick: () => edit(r, { t_s: r.pressed_t_s - NUDGE_S }) }, "−0.1 s"),
          h("button", { type: "button", hook: "live-label-later", "aria-label": `0.1 s later`,
            onclick: () => edit(r, { t_s: r.pressed_t_s + NUDGE_S }) }, "+0.1 s"),
          h("button", { type: "button", hook: "live-label-delete", onclick: () => removeRow(r) }, "Delete")));
      }))));
    if (focused) {
      const row = labelList.querySelector(`[data-client-id="${focused[1]}"]`);
      const target = row && row.querySelector(`[data-hook="${focused[0]}"]`);
      if (target) target.focus();
    }
  }

  function asLabel(r) {
    return r.label || { client_id: r.client_id, id: r.id, mode: r.mode, pressed_t_s: r.pressed_t_s,
      latency_correction_s: r.latency_correction_s };
  }

  function edit(r, changes) {
    outbox.editLabel(asLabel(r), s.trial.id, changes);
    say(changes.mode ? `Label changed to ${MODES[changes.mode].label}.` : "Label time moved.");
    renderLabels();
  }

  function removeRow(r) {
    const outcome = outbox.removeLabel(asLabel(r), s.trial.id);
    if (outcome === "dropped") s.serverLabels.delete(r.client_id);
    say(`${MODES[r.mode].label} label at ${secs(r.corrected_t_s - Date.parse(s.trial.started_at) / 1000, 1)} removed.`);
    renderLabels();
  }

  function undo() {
    const rows = visibleLabels();
    if (!rows.length) { say("Nothing to undo."); return; }
    const last = rows.reduce((a, b) => (b.pressed_t_s > a.pressed_t_s ? b : a));
    removeRow(last);
  }

  async function saveLatency(event) {
    event.preventDefault();
    latencyError.textContent = "";
    const value = Number(latencyInput.value);
    if (latencyInput.value === "" || !Number.isFinite(value) || value < 0 || value > 2) {
      latencyInput.setAttribute("aria-invalid", "true");
      latencyError.textContent = "Enter a latency between 0 and 2 seconds.";
      return;
    }
    latencyInput.removeAttribute("aria-invalid");
    const button = latencyForm.querySelector("button");
    button.disabled = true;
    try {
      const user = await api.patch("/auth/me", { reaction_latency_s: value }, { signal });
      s.latencyS = Number.isFinite(user.reaction_latency_s) ? user.reaction_latency_s : value;
      latencyInput.value = s.latencyS.toFixed(2);
      ctx.setUser(user);
      say(`Reaction latency saved: ${secs(s.latencyS)}.`);
      latencyError.textContent = "";
      latencyForm.dataset.saved = String(s.latencyS);
    } catch (err) {
      if (err.name !== "AbortError") latencyError.textContent = `Not saved: ${err.message}`;
    } finally {
      button.disabled = false;
    }
  }
  latencyForm.addEventListener("submit", saveLatency);

  // ---- keyboard ---------------------------------------------------------------------------
  function onKey(event) {
    if (event.defaultPrevented || typing(event.target) || typing(document.activeElement)) return;
    if (document.querySelector("dialog[open]")) return;
    const key = event.key.toLowerCase();
    const undoKey = (key === "backspace" && !event.ctrlKey && !event.metaKey && !event.altKey)
      || (key === "z" && (event.ctrlKey || event.metaKey) && !event.shiftKey && !event.altKey);
    if (undoKey) {
      event.preventDefault();
      if (!event.repeat && s.trial) undo();
      return;
    }
    if (event.ctrlKey || event.metaKey || event.altKey) return;
    const mode = KEY_MODES[key];
    if (!mode) return;
    event.preventDefault();
    if (!event.repeat) press(mode, event.timeStamp);
  }
  document.addEventListener("keydown", onKey);

  const unsubscribe = outbox.subscribe((event) => {
    if (event.type === "acked" && s.trial && event.label && event.label.trial_id === s.trial.id) {
      s.serverLabels.set(event.label.client_id, event.label);
    } else if (event.type === "removed") {
      s.serverLabels.delete(event.entry.client_id);
    }
    renderLabels();
  });

  // ---- start ------------------------------------------------------------------------------
  deviceSelect.addEventListener("change", () => { s.deviceId = Number(deviceSelect.value) || null; renderDevice(); });
  if (ctx.query.subject) subjectSelect.value = String(ctx.query.subject);
  if (ctx.query.device) deviceSelect.value = String(ctx.query.device);
  s.deviceId = Number(deviceSelect.value) || null;
  renderConnection();
  renderDevice();
  renderClock();
  renderTrial();
  renderLabels();
  outbox.start(s.user);
  void measureClock();
  timers.push(setInterval(() => void measureClock(), CLOCK_REFRESH_MS));
  timers.push(setInterval(() => void pollDevices(), DEVICE_POLL_MS));
  timers.push(setInterval(() => { renderTrialInfo(); renderOutbox(); }, 1000));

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
      if (err.name === "AbortError") throw err;
      if (err.status === 404) writeStored(null);
      else setNotice(message(`The running trial could not be reopened: ${err.message}`));
    }
  }

  return () => {
    s.closed = true;
    closeSocket("stopped");
    timers.forEach(clearInterval);
    clearTimeout(s.refetchTimer);
    document.removeEventListener("keydown", onKey);
    unsubscribe();
    plot.destroy();
  };
}
