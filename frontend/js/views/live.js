// Live session: the observer's page while the subject walks. Choose subject and device,
// start/stop a trial, watch θ and the device's detected mode arrive over the WebSocket, and
// label the subject's real mode changes with four large buttons (keys W S A D).
// This module assembles the page; the parts are in js/live/: setup.js (the trial form),
// trial.js (the trial flow: start, resume, stop), status.js (the status strip: connection,
// device, clock, outbox), stream.js (WebSocket → θ plot), labels.js (mode buttons, latency,
// label list, undo/edit, keyboard), aids.js (trial timer, the protocol's next mode, the warning
// when data stop, the mode keys), run.js (the session's personalization run, its exploration
// trials with the banner while one records, "labels done", the scoreboard). They share the page
// state `s` below.

import * as api from "../api.js";
import { h, replace } from "../dom.js";
import { createAids } from "../live/aids.js";
import { createLabels } from "../live/labels.js";
import { createRunPanel } from "../live/run.js";
import { createSetup } from "../live/setup.js";
import { createStatus } from "../live/status.js";
import { createStream } from "../live/stream.js";
import { createTrialFlow } from "../live/trial.js";
import * as outbox from "../outbox.js";

const DEFAULT_LATENCY_S = 0.25;

/** The page state shared by the parts of js/live/. */
function pageState(me, user, subjects, devices) {
  return {
    user: me || user, subjects, devices,
    latencyS: Number.isFinite(me && me.reaction_latency_s) ? me.reaction_latency_s : DEFAULT_LATENCY_S,
    clock: null, clockError: null, clockBusy: false,
    trial: null, subjectId: null, deviceId: null,
    serverLabels: new Map(), ws: null, wsState: "idle", wsTries: 0, wsTimer: null,
    wsProblem: null, apiOk: true, apiProblem: null, chunks: 0, closed: false,
    wsOpenedAt: null, lastChunkAt: null, // when the socket said hello, when the last chunk came
  };
}

export async function render(main, ctx) {
  const { signal } = ctx;
  const [me, subjects, devices] = await Promise.all([
    api.me().catch(() => ctx.user),
    api.get("/subjects", { limit: 1000 }, { signal }),
    api.get("/devices", {}, { signal }),
  ]);
  const s = pageState(me, ctx.user, subjects, devices);
  const notice = h("div", { class: "live-notice", hook: "live-notice" });
  const announce = h("p", { class: "sr-only", hook: "live-announce", "aria-live": "polite" });
  const say = (text) => { announce.textContent = text; };
  const setNotice = (...children) => { replace(notice, children); };

  const parts = {};
  const status = parts.status = createStatus(s, { signal });
  const setup = parts.setup = createSetup(s, { subjects, devices, status, onStart: () => void flow.startTrial() });
  const run = parts.run = createRunPanel(s, { signal, setup, say });
  const stream = parts.stream = createStream(s, { signal, status, onTrial: () => flow.renderTrial(),
    onStopped: (trial) => flow.trialStopped(trial), onLabels: () => labels.render(), setNotice,
    onScoreboard: (runId) => run.scoreboardChanged(runId) });
  const aids = createAids(s, { labelsOf: () => parts.labels,
    deviceSerial: () => (status.deviceOf(s.deviceId) || { serial: "the device" }).serial });
  const labels = parts.labels = createLabels(s, { signal, plot: stream.plot, status, say,
    setUser: ctx.setUser, aids });
  const flow = createTrialFlow(s, { signal, parts, setNotice, say });

  replace(main, h("section", { class: "live" },
    status.el,
    h("h1", {}, "Live session"),
    run.banner,
    setup.form,
    notice,
    h("div", { class: "live-grid" }, stream.panel, labels.act),
    labels.list,
    run.el,
    run.board,
    announce));

  const { deviceSelect, subjectSelect } = setup;
  deviceSelect.addEventListener("change", () => {
    s.deviceId = Number(deviceSelect.value) || null;
    status.renderDevice();
    if (!s.trial) void run.refresh();
  });
  subjectSelect.addEventListener("change", () => { if (!s.trial) void run.refresh(); });
  if (ctx.query.subject) subjectSelect.value = String(ctx.query.subject);
  if (ctx.query.device) deviceSelect.value = String(ctx.query.device);
  s.deviceId = Number(deviceSelect.value) || null;
  status.renderConnection();
  status.renderDevice();
  status.renderClock();
  flow.renderTrial();
  labels.render();
  outbox.start(s.user);
  status.start();
  const tick = setInterval(() => { setup.renderInfo(); status.renderOutbox(); }, 1000);
  const cleanup = () => {
    s.closed = true;
    stream.close("stopped");
    status.stop();
    clearInterval(tick);
    labels.destroy();
    aids.destroy();
    run.destroy();
    stream.destroy();
  };

  try {
    await flow.reopenStored();
  } catch (err) {
    cleanup(); // left while reopening (an AbortError): the router never gets this view's cleanup
    throw err;
  }
  return cleanup;
}
