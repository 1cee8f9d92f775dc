// The observer's reaction latency on the live page: a form that shows it and saves a new value
// (PATCH /auth/me). Every press is stamped earlier by this much (js/live/labels.js).

import * as api from "../api.js";
import { field, h } from "../dom.js";
import { secs } from "./common.js";

/** The latency form; a saved value goes into s.latencyS (and the shell's user, by setUser). */
export function createLatencyForm(s, { signal, say, setUser }) {
  const latencyInput = h("input", { type: "number", hook: "live-latency", min: "0", max: "2",
    step: "0.01", inputmode: "decimal", value: s.latencyS.toFixed(2), required: true });
  const latencyError = h("span", { class: "field-error", hook: "live-latency-error", role: "alert" });
  const latencyForm = h("form", { class: "live-latency", hook: "live-latency-form",
    "aria-label": "Reaction latency" },
  field("Your reaction latency (s)", latencyInput,
    "Subtracted from every press: the label's time is the press time minus this."),
  h("button", { type: "submit", hook: "live-latency-save" }, "Save"), latencyError);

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
      setUser(user);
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
  return latencyForm;
}
