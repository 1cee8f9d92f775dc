// The pieces every electronic-signature dialog shares: approving a set (js/tuning/approval.js)
// and signing a candidate for one trial only (js/live/explore-dialog.js). The password is typed
// again under the signer's name, and the dialog is modal and gives the focus back to its opener.

import { field, h } from "./dom.js";

/**
 * The password input (data-hook `hookName`) and the fields that show it: who signs (hidden,
 * for password managers and screen readers; not editable) and the labelled password.
 */
export function signatureFields(email, hookName) {
  const password = h("input", { type: "password", required: true, autocomplete: "current-password",
    hook: hookName, name: "password" });
  return { password, fields: [
    h("input", { type: "text", name: "username", autocomplete: "username", value: email, hidden: true,
      readonly: true }),
    field("Password", password),
  ] };
}

/** Show `dialog` modally inside `host`; closed, it is removed and `opener` has the focus again. */
export function openDialog(host, dialog, opener, first) {
  host.append(dialog);
  dialog.addEventListener("close", () => { dialog.remove(); opener.focus(); });
  dialog.showModal();
  first.focus();
}
