// The live page's status strip, always in view: the live connection and whether the server
// is reachable, the chosen device (polled), the clock offset to the server (measured at load,
// every 5 minutes and on request; presses are stamped with it) and the label outbox.
// Everything is read from the page state `s` shared with views/live.js.

import * as api from "../api.js";
import { ago, badge, h, replace, when } from "../dom.js";
import * as outbox from "../outbox.js";
import { STALL_S, dataGapS, secs } from "./common.js";

const DEVICE_POLL_MS = 4000;
const CLOCK_REFRESH_MS = 5 * 60 * 1000;

const signed = (value, digits = 3) => {
  const rounded = Number(value.toFixed(digits));
  return `${rounded >= 0 ? "+" : "−"}${Math.abs(rounded).toFixed(digits)} s`;
};

/** The strip (`el`) and its render functions; start() measures the clock and polls devices. */
export function createStatus(s, { signal }) {
  const wsStat = h("span", { hook: "live-status-ws" });
  const apiStat = h("span", { hook: "live-status-api" });
  const deviceStat = h("span", { hook: "live-status-device" });
  const clockStat = h("span", { hook: "live-status-clock" });
  const outboxStat = h("span", { hook: "live-status-outbox" });
  const clockButton = h("button", { type: "button", class: "small-button", hook: "live-clock-measure",
    onclick: () => measureClock() }, "Re-measure");
  const sendNow = h("button", { type: "button", class: "small-button", hook: "live-outbox-send",
    hidden: true, onclick: () => outbox.flush() }, "Send now");
  const el = h("div", { class: "live-status", hook: "live-status" },
    h("div", { class: "live-stat", hook: "live-status-connection" },
      h("span", { class: "live-stat-name" }, "Connection"), wsStat, apiStat),
    h("div", { class: "live-stat" }, h("span", { class: "live-stat-name" }, "Device"), deviceStat),
    h("div", { class: "live-stat" }, h("span", { class: "live-stat-name" }, "Clock"), clockStat,
      clockButton),
    h("div", { class: "live-stat" }, h("span", { class: "live-stat-name" }, "Labels"), outboxStat,
      sendNow));
  const timers = [];
  const deviceOf = (id) => s.devices.find((x) => x.id === id) || null;

  /** An open socket of a recording trial: are samples coming? [text, kind, data state]. */
  function flow() {
    if (!s.trial || s.trial.status !== "recording") return ["live: connected", "ok", "idle"];
    const since = dataGapS(s);
    if (since < STALL_S) return ["live: receiving", "ok", "receiving"];
    const gap = `${Math.floor(since)} s`;
    return s.lastChunkAt ? [`live: no data for ${gap}: is the device streaming?`, "bad", "stalled"]
      : [`live: connected, no data yet (${gap})`, "warn", "waiting"];
  }

  function renderConnection() {
    const ws = {
      idle: ["no trial", "neutral"], connecting: ["live: connecting…", "warn"],
      closed: ["live: reconnecting…", "bad"], stopped: ["live: closed", "neutral"],
    }[s.wsState] || (s.wsState === "open" ? flow() : ["live: ?", "neutral"]);
    replace(wsStat, badge(ws[0], ws[1]));
    wsStat.title = s.wsProblem || "";
    wsStat.dataset.state = s.wsState;
    wsStat.dataset.data = s.wsState === "open" ? ws[2] : "";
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
    // Version 0: the Table I defaults, signed for a subject with no approved set.
    const applied = [null, undefined, 0].includes(device.applied_version)
      ? "Table I defaults" : `thresholds v${device.applied_version}`;
    replace(deviceStat, h("strong", {}, device.serial), " ",
      badge(device.online ? "online" : "offline", device.online ? "ok" : "bad"), " ",
      h("span", { class: "small" }, `seen ${ago(device.last_seen_at)} · ${applied}`,
        device.in_sync ? "" : " (not yet the desired set)"),
      device.active_trial ? h("span", { class: "small" }, ` · recording trial ${device.active_trial.number}`) : null,
      device.exploration_desired ? h("span", { class: "small", hook: "live-status-exploration" },
        ` · single trial: candidate v${device.exploration_desired.version}`) : null);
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

  /** Record whether the last request reached the server (err: the ApiError when not). */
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

  return {
    el, deviceOf, renderConnection, renderDevice, renderClock, renderOutbox, reachable,
    /** Measure the clock now and every 5 minutes; poll the devices every 4 s. */
    start() {
      void measureClock();
      timers.push(setInterval(() => void measureClock(), CLOCK_REFRESH_MS));
      timers.push(setInterval(() => { if (s.wsState === "open") renderConnection(); }, 1000));
      timers.push(setInterval(() => void pollDevices(), DEVICE_POLL_MS));
    },
    stop() {
      timers.forEach(clearInterval);
    },
  };
}
