// Devices: the fleet, refreshed every 5 s while the page is open (desired vs applied thresholds,
// a candidate signed for one exploration trial, online, active trial, last rejection); admins
// register devices and rotate their tokens (a token is shown once, in a dialog).

import * as api from "../api.js";
import { ago, badge, empty, field, h, replace, showError, table, timeOfDay, when } from "../dom.js";

const REFRESH_MS = 5000;
const EXO_MODELS = [["ewalk", "eWalk"], ["autonomyo", "Autonomyo"], ["other", "Other"]];
const EXO_LABEL = Object.fromEntries(EXO_MODELS);
const CODE_PATTERN = /^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$/;

// Version 0 is the exoskeleton's Table I defaults, signed for a subject with no approved set.
const version = (v) => (v === null || v === undefined ? null : v === 0 ? "defaults" : `v${v}`);

/** The subject each device follows: that of its newest session that has not ended. */
function subjectsByDevice(sessions) {
  const found = new Map();
  for (const s of sessions || []) {
    if (s.ended_at || s.device_id === null || found.has(s.device_id)) continue;
    found.set(s.device_id, s);
  }
  return found;
}

/** What the device says of the single-trial document it holds (its report's status). */
const HOLDS = { pending: "holds it, not applied yet", in_force: "running it", reverting: "going back to the approved set",
  ended: "back on the approved set" };

/** A candidate the server serves for one exploration trial, or one the device still reports holding. */
function explorationLine(d) {
  const served = d.exploration_desired;
  const held = d.exploration_reported;
  const holding = held && held.status !== "ended";
  if (!served && !holding) return null;
  const reported = held && (!served || held.document_hash === served.document_hash);
  const trial = served && d.active_trial && d.active_trial.id === served.trial_id ? ` ${d.active_trial.number}` : "";
  return h("div", { class: "fleet-exploration", hook: "devices-exploration", dataset: {
    status: reported ? held.status : "served", version: served ? String(served.version) : "" } },
  badge("single trial", "warn"), " ",
  served ? `candidate v${served.version} for trial${trial} only, until ${timeOfDay(served.not_after)}`
    : "no longer served", h("span", { class: "muted small" }, ` · device: ${reported ? HOLDS[held.status]
    || held.status : "not reported yet"}`));
}

function thresholdsCell(d) {
  const desired = version(d.desired_version);
  const applied = version(d.applied_version);
  return h("div", { class: "fleet-stack" }, h("div", { class: "fleet-sync" },
    h("span", { hook: "devices-desired", title: "desired (approved set of the session's subject)" },
      desired || h("span", { class: "muted" }, "none")),
    h("span", { "aria-hidden": "true", class: "muted" }, " → "),
    h("span", { class: "fleet-sr" }, " applied "),
    h("span", { hook: "devices-applied", title: "applied (reported by the device)" },
      applied || h("span", { class: "muted" }, "none")),
    " ",
    syncBadge(d)),
  explorationLine(d));
}

/** In sync, or why not: a device never seen or offline is waiting, not out of sync. */
function syncBadge(d) {
  const desired = version(d.desired_version);
  const sync = (state, kind, text, title) => h("span", { class: `badge ${kind}`, hook: "devices-sync",
    dataset: { sync: state }, title }, text);
  if (!d.last_seen_at) { // "none → none" is no proof of anything
    return sync("never-seen", "neutral", "○ never connected",
      desired ? `it gets ${desired} when it first connects` : "nothing desired yet");
  }
  if (d.in_sync) return sync("in-sync", "ok", "✓ in sync", "the device reports the desired set applied");
  if (!d.online) {
    return sync("offline", "neutral", desired ? `○ offline: ${desired} not yet applied` : "○ offline",
      "it applies the desired set at a safe moment once it is back");
  }
  return sync("out-of-sync", "bad", "✗ out of sync", "online, and not running the desired set");
}

function connectionCell(d) {
  const seen = d.last_seen_at
    ? h("span", { class: "muted small", dataset: { ago: d.last_seen_at },
      title: when(d.last_seen_at) }, `seen ${ago(d.last_seen_at)}`)
    : h("span", { class: "muted small" }, "never seen");
  return h("div", { class: "fleet-stack" },
    d.online ? h("span", { class: "badge ok", hook: "devices-online" }, "● online")
      : h("span", { class: "badge neutral", hook: "devices-online" }, "○ offline"),
    seen);
}

function trialCell(d) {
  const t = d.active_trial;
  if (!t) return h("span", { class: "muted" }, "—");
  return h("a", { href: `#/trials/${t.id}`, hook: "devices-active-trial",
    dataset: { focusKey: `trial-${d.id}` } }, `Trial ${t.number}`,
  h("span", { class: "muted small" }, ` · session ${t.session_id}`), " ", badge("recording", "warn"));
}

function rejectionCell(d) {
  const r = d.last_rejection;
  if (!r) return h("span", { class: "muted" }, "—");
  return h("div", { class: "fleet-stack", hook: "devices-rejection" },
    h("span", {}, badge("rejected", "bad"), " ", r.version ? `v${r.version}` : "a document"),
    h("span", { class: "small fleet-reason" }, r.reason || ""),
    r.at ? h("span", { class: "muted small" }, when(r.at)) : null);
}

/** The table's columns; sessionOf(id) is a device's open session, rotate(d) rotates its token. */
function deviceColumns(admin, sessionOf, rotate) {
  const columns = [
    { label: "Serial", value: (d) => h("div", { class: "fleet-stack" },
      h("strong", { class: "fleet-code", hook: "devices-serial" }, d.serial),
      h("span", { class: "muted small" }, EXO_LABEL[d.exo_model] || d.exo_model)) },
    { label: "Subject (open session)", value: (d) => {
      const s = sessionOf(d.id);
      return s ? h("a", { href: `#/subjects/${s.subject_id}`, hook: "devices-subject",
        dataset: { focusKey: `subject-${d.id}` } }, s.subject_code,
      h("span", { class: "muted small" }, ` · session ${s.id}`))
        : h("span", { class: "muted", hook: "devices-subject" }, "no open session");
    } },
    { label: "Thresholds: desired → applied", value: thresholdsCell },
    { label: "Connection", value: connectionCell },
    { label: "Active trial", value: trialCell },
    { label: "Last rejection", value: rejectionCell },
  ];
  if (admin) {
    columns.push({ label: "Token", value: (d) => h("button", { type: "button",
      hook: "devices-rotate", dataset: { serial: d.serial, focusKey: `rotate-${d.id}` },
      "aria-label": `Rotate the token of ${d.serial}`,
      onclick: () => rotate(d) }, "Rotate…") });
  }
  return columns;
}

function noDevices(admin) {
  return empty("No devices registered yet",
    admin ? "Register each exoskeleton below with its serial and model. The token shown once "
      + "goes on the exoskeleton's computer (exotune device run --token-file …); the device "
      + "shows as online once it connects."
      : "An admin registers each exoskeleton with its serial and model; it then appears here.");
}

export async function render(main, ctx) {
  const admin = ctx.hasRole("admin");
  let devices = [];
  let sessions = new Map();
  let updatedAt = null;
  let refreshTimer = null;

  const updated = h("span", { class: "muted small", hook: "devices-updated" }, "");
  const refreshError = h("p", { class: "field-error", hook: "devices-refresh-error",
    role: "status" });
  const list = h("div", { hook: "devices-list" });
  const tokenDialog = makeTokenDialog();
  const confirmDialog = makeConfirmDialog();

  const columns = deviceColumns(admin, (id) => sessions.get(id), (d) => rotate(d));

  function draw() {
    const focused = document.activeElement && list.contains(document.activeElement)
      ? document.activeElement.dataset.focusKey : null;
    if (!devices.length) {
      replace(list, noDevices(admin));
      return;
    }
    const tbl = table(columns, devices, { hookName: "devices-table",
      rowHook: (d) => ({ hook: "devices-row", serial: d.serial, deviceId: String(d.id) }),
      caption: "Desired: the approved threshold set of the subject of the device's open session. "
        + "Applied: what the device reports. Single trial: a candidate signed for one exploration "
        + "trial, beside the approved set. Online: seen within the last 90 s." });
    tbl.classList.add("fleet-table");
    replace(list, tbl);
    if (focused) {
      const again = list.querySelector(`[data-focus-key="${focused}"]`);
      if (again) again.focus();
    }
  }

  function tick() {
    if (updatedAt) updated.textContent = `updated ${ago(new Date(updatedAt).toISOString())}`;
    for (const el of list.querySelectorAll("[data-ago]")) {
      el.textContent = `seen ${ago(el.dataset.ago)}`;
    }
  }

  async function load() {
    const [found, open] = await Promise.allSettled([
      api.get("/devices", {}, { signal: ctx.signal }),
      // `open` and `device_id` filters are newer than the list; ended sessions are skipped anyway.
      api.get("/sessions", { open: true, limit: 1000 }, { signal: ctx.signal }),
    ]);
    if (found.status === "rejected") throw found.reason;
    devices = found.value;
    sessions = open.status === "fulfilled" ? subjectsByDevice(open.value) : new Map();
    updatedAt = Date.now();
    refreshError.textContent = "";
    draw();
    tick();
  }

  function schedule() {
    clearTimeout(refreshTimer);
    if (ctx.signal.aborted) return;
    refreshTimer = setTimeout(async () => {
      // Not while hidden, nor under an open dialog (a redraw would drop the focus to return to).
      if (!document.hidden && !tokenDialog.el.open && !confirmDialog.el.open) {
        try {
          await load();
        } catch (err) {
          if (err.name === "AbortError") return;
          refreshError.textContent = `Could not refresh: ${err.message} Retrying every 5 s.`;
        }
      }
      schedule();
    }, REFRESH_MS);
  }

  function showToken(device, verb) {
    tokenDialog.open(device, verb);
  }

  async function rotate(device) {
    const ok = await confirmDialog.ask(device);
    if (!ok) return;
    try {
      const result = await api.post(`/devices/${device.id}/rotate-token`, undefined,
        { signal: ctx.signal });
      showToken(result, "rotated");
      await load();
    } catch (err) {
      showError(err, `The token of ${device.serial} could not be rotated`);
    }
  }

  const tools = admin ? registerPanel(ctx, async (device) => {
    showToken(device, "registered");
    try { await load(); } catch (err) { showError(err, "The device list could not be reloaded"); }
  }) : h("p", { class: "muted small", hook: "devices-admin-only" },
    "Only an admin registers devices and rotates their tokens.");

  replace(main,
    h("div", { class: "fleet-head" },
      h("h1", {}, "Devices"),
      h("p", { class: "fleet-live" }, h("span", { class: "fleet-pulse", "aria-hidden": "true" }),
        "Refreshes every 5 s · ", updated)),
    refreshError,
    list,
    tools,
    tokenDialog.el,
    confirmDialog.el);
  await load();
  const ticker = setInterval(tick, 1000);
  schedule();
  return () => {
    clearInterval(ticker);
    clearTimeout(refreshTimer);
    tokenDialog.close();
    confirmDialog.close();
  };
}

function registerPanel(ctx, onRegistered) {
  const serial = h("input", { name: "serial", required: true, maxlength: 64, autocomplete: "off",
    spellcheck: "false", hook: "devices-register-serial", placeholder: "e.g. EXO-0042" });
  const model = h("select", { name: "exo_model", hook: "devices-register-model" },
    EXO_MODELS.map(([value, label]) => h("option", { value }, label)));
  const submit = h("button", { type: "submit", class: "primary", hook: "devices-register-submit" },
    "Register device");
  const error = h("p", { class: "field-error", hook: "devices-register-error", role: "alert" });
  const form = h("form", { novalidate: true, hook: "devices-register-form",
    "aria-labelledby": "devices-register-title" },
  h("div", { class: "row" },
    field("Serial number", serial),
    field("Exoskeleton model", model),
    submit),
  error);
  serial.addEventListener("input", () => serial.removeAttribute("aria-invalid"));
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    error.textContent = "";
    const value = serial.value.trim();
    if (!CODE_PATTERN.test(value)) {
      error.textContent = value ? "A serial is 1 to 64 letters, digits, '.', '_' or '-', starting "
        + "with a letter or digit." : "Enter the device's serial number.";
      serial.setAttribute("aria-invalid", "true");
      serial.focus();
      return;
    }
    submit.disabled = true;
    submit.textContent = "Registering…";
    try {
      const device = await api.post("/devices", { serial: value, exo_model: model.value },
        { signal: ctx.signal });
      form.reset();
      await onRegistered(device);
    } catch (err) {
      if (err.name === "AbortError") return;
      error.textContent = err.message;
      serial.setAttribute("aria-invalid", "true");
      serial.focus();
    } finally {
      submit.disabled = false;
      submit.textContent = "Register device";
    }
  });
  return h("section", { class: "panel fleet-register", "aria-labelledby": "devices-register-title" },
    h("h2", { id: "devices-register-title" }, "Register a device"),
    h("p", { class: "muted small" }, "The serial as printed on the exoskeleton's computer. "
      + "Its token is shown once, right after registering."),
    form);
}

/** The dialog that shows a new token once, with a Copy button. */
function makeTokenDialog() {
  const title = h("h2", { id: "devices-token-title" }, "Device token");
  const value = h("textarea", { readonly: true, rows: 2, spellcheck: "false", class: "fleet-token",
    hook: "devices-token-value", "aria-labelledby": "devices-token-label" });
  const status = h("span", { class: "small", hook: "devices-token-copy-status",
    "aria-live": "polite" });
  const copy = h("button", { type: "button", class: "primary", hook: "devices-token-copy" },
    "Copy token");
  const done = h("button", { type: "button", hook: "devices-token-close" }, "Done");
  const el = h("dialog", { hook: "devices-token-dialog", "aria-labelledby": "devices-token-title" },
    title,
    h("p", { hook: "devices-token-warning" }, h("strong", {},
      "This token is shown only now; store it on the device."),
    " Put it in the file given to exotune device run --token-file. It cannot be shown again: "
      + "if it is lost, rotate the token."),
    h("p", { id: "devices-token-label", class: "muted small" }, "Token"),
    value,
    h("div", { class: "actions" }, status, copy, done));

  copy.addEventListener("click", async () => {
    value.focus();
    value.select();
    try {
      if (!navigator.clipboard || !navigator.clipboard.writeText) throw new Error("no clipboard");
      await navigator.clipboard.writeText(value.value);
      status.textContent = "Copied to the clipboard.";
    } catch {
      status.textContent = "The browser did not allow copying: the token is selected, "
        + "press Ctrl+C (⌘C) to copy it.";
    }
  });
  done.addEventListener("click", () => el.close());
  el.addEventListener("close", () => { value.value = ""; status.textContent = ""; });
  return {
    el,
    open(device, verb) {
      title.textContent = `Token of ${device.serial} (${verb})`;
      value.value = device.token;
      status.textContent = "";
      if (!el.open) el.showModal();
      value.focus();
      value.select();
    },
    close() { if (el.open) el.close(); },
  };
}

/** The confirmation before rotating a token; ask(device) resolves to true to go ahead. */
function makeConfirmDialog() {
  const text = h("p", {});
  const cancel = h("button", { type: "button", hook: "devices-rotate-cancel" }, "Cancel");
  const ok = h("button", { type: "button", class: "danger", hook: "devices-rotate-confirm" },
    "Rotate token");
  const el = h("dialog", { hook: "devices-rotate-dialog", "aria-labelledby": "devices-rotate-title" },
    h("h2", { id: "devices-rotate-title" }, "Rotate the token?"), text,
    h("div", { class: "actions" }, cancel, ok));
  let resolve = null;
  const finish = (answer) => {
    if (resolve) resolve(answer);
    resolve = null;
    if (el.open) el.close();
  };
  cancel.addEventListener("click", () => finish(false));
  ok.addEventListener("click", () => finish(true));
  el.addEventListener("close", () => finish(false));
  return {
    el,
    ask(device) {
      replace(text, "The current token of ", h("strong", {}, device.serial),
        " stops working at once. The device cannot connect until the new token, shown once "
        + "next, is stored on it.");
      el.showModal();
      cancel.focus();
      return new Promise((r) => { resolve = r; });
    },
    close() { finish(false); },
  };
}
