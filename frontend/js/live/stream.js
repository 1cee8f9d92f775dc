// The live signal: the trial's WebSocket (reconnect with back-off; after every (re)connect the
// labels and the last samples are refetched to fill any gap) feeding the θ plot, and the
// "device mode now" readout. window.exotuneLive records when each chunk arrived and was drawn
// (read by the browser tests and the latency benchmark).

import * as api from "../api.js";
import { createLivePlot } from "../charts/live.js";
import { MODES, h, modeChip, replace, showError } from "../dom.js";
import { message, recording, writeStored } from "./common.js";

const SAMPLES_MAX_POINTS = 12000;
const REFETCH_RETRY_MS = 3000;
const WS_BACKOFF_S = [0.5, 1, 2, 4, 8, 10];

const freshStats = () => ({ lastDrawnSeq: null, drawnAt: {}, receivedAt: {}, frameMs: [] });

/**
 * The signal panel (`panel`) and its stream, on the page state `s`. The callbacks reach back
 * into the page: onTrial() re-renders the trial, onStopped(trial) when the trial has stopped,
 * onLabels() when the server's labels changed, setNotice(node) for a page-level message,
 * onScoreboard(runId) when the personalization run's scoreboard changed (js/live/run.js).
 */
export function createStream(s, { signal, status, onTrial, onStopped, onLabels, setNotice,
  onScoreboard = () => {} }) {
  const plotEl = h("div", { class: "live-plot", hook: "live-plot", role: "img",
    "aria-label": "Thigh angle θ over the last 30 seconds, with the device's detected mode "
      + "as a band below it and the labels as vertical lines." });
  const deviceMode = h("span", { hook: "live-device-mode" }, "—");
  const candidateMode = h("span", { hook: "live-candidate-mode" }, "—");
  const candidateNow = h("span", { class: "small", hook: "live-candidate-now", hidden: true },
    "Candidate now: ", candidateMode);
  const candidateLegend = h("span", { hook: "live-candidate-legend", hidden: true });
  const panel = h("section", { class: "panel live-signal", "aria-label": "Live signal" },
    h("div", { class: "row live-signal-head" },
      h("h2", {}, "θ and the device's mode"),
      h("span", { class: "grow" }),
      h("span", { class: "small" }, "Device mode now: ", deviceMode), candidateNow),
    plotEl,
    h("p", { class: "small muted live-legend" }, "Band: the device's own detected mode — ",
      Object.keys(MODES).map((m) => [modeChip(m), " "]),
      candidateLegend,
      "Lines: your labels (dotted until the server has them)."));

  const plot = createLivePlot(plotEl, { onDrawn: recordDrawn });
  window.exotuneLive = freshStats();
  let refetchTimer = null;

  function recordDrawn(seqs, drawMs) {
    const at = performance.timeOrigin + performance.now();
    const live = window.exotuneLive;
    if (seqs.length) live.frameMs.push(drawMs); // (a frame of shadow modes alone is not a chunk's)
    if (live.frameMs.length > 5000) live.frameMs.splice(0, 1000);
    for (const seq of seqs) {
      live.drawnAt[seq] = at;
      if (live.lastDrawnSeq === null || seq > live.lastDrawnSeq) live.lastDrawnSeq = seq;
    }
    plotEl.dataset.lastSeq = String(live.lastDrawnSeq);
    const current = plot.currentMode();
    replace(deviceMode, current ? modeChip(current) : "—");
    showCandidate();
  }

  /** The candidate's band, once shadow messages arrive: its step, its mode now, the legend. */
  function showCandidate() {
    const shadow = plot.shadowInfo();
    candidateNow.hidden = !shadow;
    candidateLegend.hidden = !shadow;
    plotEl.dataset.candidateStep = shadow ? String(shadow.step) : "";
    plotEl.dataset.candidateSetId = shadow ? String(shadow.setId) : "";
    plotEl.dataset.shadowSeq = shadow ? String(shadow.lastSeq) : "";
    if (!shadow) return;
    plotEl.setAttribute("aria-label", "Thigh angle θ over the last 30 seconds, with the device's "
      + `detected mode as a band below it, the mode the candidate of step ${shadow.step} detects in `
      + "shadow as a second band under that, and the labels as vertical lines.");
    replace(candidateMode, shadow.mode ? modeChip(shadow.mode) : "—");
    candidateLegend.textContent = `Under it: the candidate of step ${shadow.step} in shadow (what `
      + "it would detect; the device keeps its approved set). ";
  }

  function connect() {
    if (s.closed || !recording(s)) return;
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
    status.renderConnection();
    ws.addEventListener("message", (event) => {
      let msg;
      try { msg = JSON.parse(event.data); } catch { return; }
      if (s.ws === ws) handle(msg);
    });
    ws.addEventListener("close", (event) => {
      if (s.ws !== ws) return;
      s.ws = null;
      if (s.closed || !recording(s)) return;
      if (event.code === 4401) { void api.me().catch(() => {}); return; }
      if (event.code === 4404 || event.code === 4403) {
        s.wsState = "stopped";
        s.wsProblem = event.code === 4404 ? `Trial ${trialId} does not exist (any more).`
          : "The server refused this page's connection (foreign origin).";
        if (event.code === 4404) writeStored(null);
        setNotice(message(s.wsProblem));
        status.renderConnection();
        return;
      }
      s.wsProblem = event.code === 1013 ? "The server dropped this page for being slow; catching up."
        : `Connection lost (code ${event.code}).`;
      reconnectLater(event.code === 1013);
    });
  }

  function reconnectLater(soon) {
    s.wsState = "closed";
    status.renderConnection();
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
    status.renderConnection();
  }

  function handle(msg) {
    if (msg.type === "hello") {
      s.wsState = "open";
      s.wsOpenedAt = Date.now();
      s.lastChunkAt = null; // the samples of the gap are refetched; new ones restart the count
      s.wsTries = 0;
      s.wsProblem = null;
      if (msg.trial) {
        s.trial = msg.trial;
        s.chunks = msg.trial.chunk_count || 0;
      }
      status.renderConnection();
      onTrial();
      void refetch();
      onScoreboard(undefined); // what changed while the socket was away
      if (msg.trial && msg.trial.status !== "recording") onStopped(msg.trial);
    } else if (msg.type === "chunk") {
      window.exotuneLive.receivedAt[msg.seq] = performance.timeOrigin + performance.now();
      if (s.trial && msg.trial_id === s.trial.id) {
        s.lastChunkAt = Date.now();
        if (plot.addChunk(msg)) s.chunks += 1;
      }
    } else if (msg.type === "shadow") {
      if (s.trial && msg.trial_id === s.trial.id) plot.addShadow(msg);
    } else if (msg.type === "scoreboard") {
      onScoreboard(msg.run_id);
    } else if (msg.type === "label") {
      const label = msg.label;
      if (!label || !s.trial || label.trial_id !== s.trial.id) return;
      if (msg.action === "deleted" || label.deleted_at) s.serverLabels.delete(label.client_id);
      else s.serverLabels.set(label.client_id, label);
      onLabels();
    } else if (msg.type === "trial") {
      if (msg.trial && s.trial && msg.trial.id === s.trial.id) {
        if (msg.trial.status !== "recording") onStopped(msg.trial);
        else { s.trial = msg.trial; onTrial(); }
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
      status.reachable(true);
      onLabels();
    } catch (err) {
      if (err.name === "AbortError" || s.closed) return;
      if (err.status === 0) status.reachable(false, err);
      else showError(err, "Could not load the trial's labels and samples");
      clearTimeout(refetchTimer);
      refetchTimer = setTimeout(() => void refetch(), REFETCH_RETRY_MS);
    }
  }

  return {
    panel, plot, connect,
    /** Close the socket (no reconnect) and show `state` (stopped) in the status strip. */
    close: closeSocket,
    /** Start the plot and the arrival records over for a newly entered trial. */
    reset(trial) {
      window.exotuneLive = freshStats();
      plot.reset(Date.parse(trial.started_at) / 1000);
    },
    destroy() {
      clearTimeout(refetchTimer);
      plot.destroy();
    },
  };
}
