// The live page's trial form: the subject and device choosers, Start / Stop trial, and the line
// that says which trial runs (number, subject, device, status, time, chunks received). Its
// buttons are driven by js/live/trial.js; everything is read from the page state `s`.

import { badge, field, h, replace, when } from "../dom.js";
import { mmss, recording, trialElapsedS } from "./common.js";


/**
 * The form (`form`) and its controls; `onStart` runs when it is submitted. render() shows
 * whether a trial records, renderInfo() the trial line; codeOf(id) names a subject.
 */
export function createSetup(s, { subjects, devices, status, onStart }) {
  const codeOf = (id) => (subjects.find((x) => x.id === id) || {}).code || `subject ${id}`;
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
  const form = h("form", { class: "panel live-setup", hook: "live-setup", "aria-label": "Trial",
    onsubmit: (event) => { event.preventDefault(); onStart(); } },
  h("div", { class: "row" }, field("Subject", subjectSelect), field("Device", deviceSelect),
    startButton, stopButton),
  trialInfo);

  /** The chosen subject and device ids (null when not chosen). */
  function selection() {
    return { subjectId: Number(subjectSelect.value) || null, deviceId: Number(deviceSelect.value) || null };
  }

  /** Show the subject and the device of the trial entered. */
  function choose(subjectId, deviceId) {
    subjectSelect.value = String(subjectId);
    deviceSelect.value = String(deviceId);
  }

  /** While a trial records: the choosers are locked and Stop replaces Start. */
  function render() {
    const rec = recording(s);
    subjectSelect.disabled = rec;
    deviceSelect.disabled = rec;
    startButton.hidden = rec;
    startButton.disabled = false;
    stopButton.hidden = !rec;
    renderInfo();
  }

  function renderInfo() {
    if (!s.trial) return;
    const rec = recording(s);
    const t = s.trial;
    const device = status.deviceOf(s.deviceId);
    const elapsed = trialElapsedS(s);
    replace(trialInfo, h("strong", {}, `Trial ${t.number}`), ` (id ${t.id}) · ${codeOf(s.subjectId)} on `
      + `${device ? device.serial : "?"} · `, badge(rec ? "recording" : t.status, rec ? "ok" : "neutral"),
    ` · ${rec ? "since" : "started"} ${when(t.started_at)} · ${mmss(elapsed)} · ${s.chunks} chunks received`);
    trialInfo.dataset.trialId = String(t.id);
    trialInfo.dataset.status = t.status;
  }

  return { form, subjectSelect, deviceSelect, startButton, stopButton, codeOf, selection, choose,
    render, renderInfo };
}
