// The dialog that signs the run's candidate for one trial only (an exploration trial; docs/
// personalization.md, "Exploration trials"): what it means for the device, the thresholds it
// changes, the signer's password and the time limit. POST /threshold-sets/{id}/explore with
// If-Match; a refusal shows the server's sentence. The signature pieces are js/signature.js's.

import * as api from "../api.js";
import { busy, field, h } from "../dom.js";
import { changedList } from "../runs/terms.js";
import { openDialog, signatureFields } from "../signature.js";

/** The server's limits of max_duration_s (schemas/exploration.ExploreIn) and its default. */
export const DURATION_S = { min: 10, max: 900, default: 300 };

/**
 * Open the dialog in `host`. `target` is {set_id, version, changed, approved}: `changed` what the
 * candidate changes ({transition: [before, after]}) from what the device runs otherwise, the
 * approved set of version `approved` (null: the Table I defaults); `etag` the subject's
 * threshold-set version the panel shows. `onGranted(grant)` after a 201, `onStale()` when the
 * person asks to reload after a 409 or 412.
 */
export function openExploreDialog(host, { user, sessionId, target, etag, signal, opener, onGranted, onStale }) {
  const { password, fields } = signatureFields(user.email, "explore-password");
  const duration = h("input", { type: "number", hook: "explore-duration", name: "max_duration_s", required: true,
    min: String(DURATION_S.min), max: String(DURATION_S.max), step: "1", inputmode: "numeric",
    value: String(DURATION_S.default) });
  const error = h("p", { class: "field-error", role: "alert", hook: "explore-error" });
  const submit = h("button", { type: "submit", class: "primary", hook: "explore-submit" }, "Sign for one trial");
  const cancel = h("button", { type: "button", hook: "explore-cancel" }, "Cancel");
  const approved = target.approved ? `the approved set (v${target.approved})` : "the approved set (here the Table I defaults)";
  const form = h("form", { novalidate: true },
    h("h2", { id: "explore-title" }, `Sign candidate v${target.version} for one trial only`),
    h("p", { hook: "explore-meaning" }, h("strong", {}, "The next trial only. "),
      `The device runs v${target.version} for the next trial started in session ${sessionId}, from that trial's `
      + `start. It goes back to ${approved} when the trial stops, when the time limit below `
      + "passes, or when it loses the connection to the server; it never keeps the candidate."),
    h("p", {}, "The candidate stays proposed: this signature is not an approval for use. Your signature, "
      + "the trial it runs in and how that trial ends are recorded in the audit log."),
    h("div", {}, h("p", { class: "small" }, target.approved ? `What it changes from the approved set `
      + `v${target.approved}:` : "What it changes from the Table I defaults:"), changedList(target.changed, "explore-changed")),
    fields,
    field("Time limit (seconds)", duration, `The device reverts after this long at the latest `
      + `(${DURATION_S.min}–${DURATION_S.max} s).`),
    error,
    h("div", { class: "actions" }, cancel, submit));
  const dialog = h("dialog", { class: "explore-dialog", hook: "explore-dialog", "aria-labelledby": "explore-title",
    dataset: { setId: String(target.set_id) } }, form);
  cancel.addEventListener("click", () => dialog.close());

  /** The reason the form cannot be sent as typed, with the field to fix (or null). */
  function invalid() {
    if (!password.value) return ["Enter your password to sign.", password];
    const seconds = Number(duration.value);
    if (duration.value === "" || !Number.isInteger(seconds) || seconds < DURATION_S.min || seconds > DURATION_S.max) {
      return [`Enter a time limit of ${DURATION_S.min} to ${DURATION_S.max} whole seconds.`, duration];
    }
    return null;
  }

  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    error.textContent = "";
    const problem = invalid();
    if (problem) { error.textContent = problem[0]; problem[1].focus(); return; }
    let grant;
    try {
      grant = await busy(submit, "Signing…", () => api.request("POST", `/threshold-sets/${target.set_id}/explore`, {
        body: { session_id: sessionId, password: password.value, max_duration_s: Number(duration.value) },
        headers: { "If-Match": etag || '"0"' }, signal }));
    } catch (err) {
      if (err.name === "AbortError") return;
      error.textContent = err.message;
      if (err.status === 409 || err.status === 412) {
        // The set, the versions or the session changed meanwhile: decide again on what is current.
        const reload = h("button", { type: "button", hook: "explore-reload" }, "Reload");
        reload.addEventListener("click", () => { dialog.close(); onStale(); });
        error.append(" ", reload);
      }
      password.value = "";
      password.focus();
      return;
    }
    dialog.close();
    onGranted(grant);
  });
  openDialog(host, dialog, opener, password);
  return dialog;
}
