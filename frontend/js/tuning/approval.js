// The decision on a job's proposed threshold set: old → new per transition, the verdict on
// unseen trials, and the approve (electronic signature: password and its meaning, with If-Match;
// for a set that is not offered, a confirmation of each thing it is approved despite) and reject
// (with a reason) dialogs. A set a personalization run proposed also shows how it did on the
// session's live trials it did not train on (the run's scoreboard); the live verdict's
// regressions are more things to approve it despite. Used by views/job.js and views/run.js.

import * as api from "../api.js";
import { TRANSITIONS, banner, busy, field, h, table, when } from "../dom.js";
import { getScoreboard } from "../runs/terms.js";
import { openDialog, signatureFields } from "../signature.js";
import { liveDespite, liveProofView } from "../runs/scoreboard.js";
import { PROOF_BASIS, num, perMinute, percent, secondsText, setBadge, unitOf, verdictLine }
  from "./terms.js";

const CHANGED = 1e-9;
/** What a signature can mean: the server's fixed list, the first is the default. */
const MEANINGS = ["approved for use", "approved for a supervised trial", "reviewed and approved"];

function delta(oldValue, newValue, unit) {
  if (oldValue === null || oldValue === undefined) return { changed: null, text: "—" };
  const d = Number(newValue) - Number(oldValue);
  if (Math.abs(d) <= CHANGED) return { changed: false, text: "unchanged" };
  const arrow = d > 0 ? "↑" : "↓";
  const sign = d > 0 ? "+" : "−";
  return { changed: true, text: `changed ${arrow} ${sign}${Math.abs(d).toFixed(2)} ${unit}` };
}

/** Old → new per transition; a changed row says so in words and with an arrow, not only colour. */
function diffTable(oldValues, newValues, oldCaption, newCaption) {
  const rows = TRANSITIONS.map((t) => ({ transition: t, old: oldValues ? oldValues[t] : null,
    new: newValues[t], ...delta(oldValues ? oldValues[t] : null, newValues[t], unitOf(t)) }));
  const el = table([
    { label: "Transition", value: (r) => h("strong", {}, r.transition) },
    { label: oldCaption, value: (r) => num(r.old), num: true },
    { label: "", value: () => h("span", { "aria-hidden": "true", class: "muted" }, "→") },
    { label: newCaption, value: (r) => num(r.new), num: true },
    { label: "Unit", value: (r) => unitOf(r.transition) },
    { label: "Change", value: (r) => (r.changed ? h("strong", { class: "change" }, r.text)
      : h("span", { class: "muted" }, r.text)) },
  ], rows, { hookName: "job-diff", rowHook: (r) => ({ transition: r.transition,
    changed: r.changed === null ? "unknown" : String(r.changed) }) });
  el.classList.add("diff");
  el.querySelectorAll('tbody tr[data-changed="true"]').forEach((tr) => tr.classList.add("changed"));
  return { el, rows };
}

/**
 * The "Proposed threshold set" panel of a job. `page` is {ctx, main, opts, who, reload};
 * `baseline` is {id, values, caption} of the thresholds the set replaces, or null.
 */
export function decisionPanel(page, { job, subject, etag, proposed, baseline }) {
  const { ctx } = page;
  const title = h("h2", { id: "job-set-title" }, "Proposed threshold set");
  const section = h("section", { class: "panel decision", hook: "job-set",
    "aria-labelledby": "job-set-title" }, title);
  if (!proposed) {
    // A result that changes no threshold proposes no set; the result says why.
    const none = job.result && job.result.threshold_set;
    section.append(h("p", { class: "muted", hook: "job-set-none" },
      none && none.proposed === false ? none.message
        : job.status === "succeeded" ? "This job's threshold set was not found among the subject's versions."
          : "Only a job that succeeded proposes a threshold set."));
    return section;
  }
  section.dataset.setId = String(proposed.id);
  section.dataset.status = proposed.status;
  const newValues = proposed.thresholds.thresholds;
  const diff = diffTable(baseline && baseline.values, newValues,
    baseline ? baseline.caption : "Before", `Proposed v${proposed.version}`);
  const changedRows = diff.rows.filter((r) => r.changed);
  const unchanged = baseline !== null && changedRows.length === 0;
  section.append(h("p", {}, `Version ${proposed.version} of ${subject.code} `,
    h("span", { hook: "job-set-status" }, setBadge(proposed.status)),
    baseline ? ` · ${changedRows.length} of 6 thresholds changed` : ""));
  if (proposed.personalization) {
    const { run_id: runId, step } = proposed.personalization;
    section.append(h("p", { class: "small", hook: "job-set-run" }, `The candidate of step ${step} of `,
      h("a", { href: `#/runs/${runId}` }, `personalization run ${runId}`),
      ": the signature dialog shows how it did on the session's live trials it did not train on."));
  }
  if (!baseline) {
    section.append(h("p", { class: "muted small" }, "Before this set the device ran the Table I "
      + "defaults; their values are not shown here."));
  }
  section.append(diff.el);
  const verdict = verdictPart(proposed);
  if (verdict) section.append(verdict);

  if (proposed.status !== "proposed") {
    const verb = proposed.status === "rejected" ? "Rejected" : "Approved";
    const decider = proposed.decided_by_email || page.who(proposed.decided_by);
    section.append(h("p", { class: `decision-note ${proposed.status}`, hook: "job-decision" },
      h("strong", {}, `${verb} by ${decider}`), ` on ${when(proposed.decided_at)}`,
      proposed.meaning ? [proposed.status === "rejected" ? " — reason: " : " — meaning: ",
        h("q", {}, proposed.meaning)] : "",
      proposed.status === "superseded" ? " (a newer version has been approved since)" : ""));
    return section;
  }
  if (!ctx.hasRole("clinician")) {
    section.append(h("p", { class: "muted", hook: "job-observer-note" }, "Approving or rejecting "
      + `a threshold set is for clinicians; you are logged in as ${ctx.user.role}.`));
    return section;
  }
  if (unchanged) {
    // What the device runs already: the server refuses to sign it (services/approvals.py).
    section.append(h("p", { class: "banner info", hook: "job-set-unchanged", role: "status" },
      `Version ${proposed.version} has the same thresholds as ${baseline.caption}: approving it `
      + "would change nothing the device runs, so it is not offered. Reject it, or leave it proposed."),
    h("div", { class: "row decision-actions" }, rejectButton(page, proposed, subject)));
    return section;
  }
  const despite = despiteOf(proposed);
  const approve = h("button", { type: "button", class: "primary", hook: "job-approve",
    dataset: { despite: String(despite.length > 0) } }, despite.length ? "Approve despite…" : "Approve…");
  const reject = rejectButton(page, proposed, subject);
  approve.addEventListener("click", () => void approveDialog(page, proposed, subject, etag, changedRows, approve,
    { stale: Boolean(job.stale) })
    .catch((err) => { if (err.name !== "AbortError") banner(err.message, "error"); }));
  section.append(h("div", { class: "row decision-actions" }, approve, reject,
    h("span", { class: "muted small" }, "Approval is signed with your password; the device uses "
      + "the approved set from its next step on.")));
  return section;
}

function rejectButton(page, proposed, subject) {
  const reject = h("button", { type: "button", hook: "job-reject" }, "Reject…");
  reject.addEventListener("click", () => rejectDialog(page, proposed, subject, reject));
  return reject;
}

/** What approving `set` must confirm it is approved despite ([] for a set offered as is). */
export function despiteOf(set) {
  const m = set.metrics || {};
  return m.offered === false ? (m.approve_despite || []) : [];
}

/** For a set not offered, what it would be approved despite; for one without a verdict, that note. */
function verdictPart(set) {
  const m = set.metrics || {};
  if (m.offered === undefined) {
    return h("p", { class: "muted small", hook: "job-set-no-verdict" }, "This set has no verdict of "
      + "this server's yet (its job ran before verdicts were recorded, or it was imported): "
      + "approving it judges it first on the subject's labelled trials; if it is not offered, "
      + "the approval is refused and the page, reloaded, shows what to confirm.");
  }
  // The verdict's sentence is in the Result panel above; here, what a decision must weigh.
  const despite = despiteOf(set);
  if (!despite.length || set.status !== "proposed") return null;
  return h("div", { class: "not-offered-panel", hook: "job-not-offered" },
    h("p", {}, h("strong", {}, "Not offered for approval. "), "A clinician can still approve it, "
      + "by confirming in the signature dialog each thing it is approved despite:"),
    h("ul", {}, despite.map((phrase) => h("li", {}, phrase))));
}

/** Accuracy, false switches per minute and time in a wrong mode before → after, from a set's metrics. */
function feelSummary(set) {
  const m = set.metrics || {};
  const rows = [
    ["Overall accuracy", "before_overall_accuracy", "after_overall_accuracy", percent],
    ["False switches", "before_false_switches_per_min", "after_false_switches_per_min", perMinute],
    ["Time in a wrong mode", "before_wrong_mode_s", "after_wrong_mode_s", secondsText],
  ].filter(([, b]) => b in m);
  if (!rows.length) return null;
  return table([
    { label: "", value: ([name]) => h("strong", {}, name) },
    { label: "Before", value: ([, b, , f]) => f(m[b]), num: true },
    { label: "After", value: ([, , a, f]) => f(m[a]), num: true },
  ], rows, { hookName: "approve-feel", rowHook: ([, b]) => ({ measure: b.replace(/^before_/, "") }),
    caption: m.proof_basis ? `Before → after ${PROOF_BASIS[m.proof_basis] || m.proof_basis}, `
      + "which it did not train on" : "Before → after on the job's evaluation trials" });
}

/** One checkbox per thing a not-offered set is approved despite; all must be ticked. */
function despiteChecks(despite) {
  const boxes = despite.map((phrase) => h("input", { type: "checkbox", name: "approve_despite",
    value: phrase, hook: "approve-despite-check" }));
  const el = h("fieldset", { class: "despite-list", hook: "approve-despite" },
    h("legend", {}, "Approve despite — tick each to confirm"),
    despite.map((phrase, k) => h("label", { hook: "approve-despite-item" }, boxes[k],
      h("span", {}, phrase))));
  return { el, boxes };
}

/**
 * For a set a personalization run proposed: "Live trials it did not train on" (approved vs this
 * candidate on them, the verdict, ready to sign or the regressions) and what it adds to confirm.
 */
async function liveProof(page, set) {
  const title = h("h3", {}, "Live trials it did not train on");
  const { run_id: runId, step } = set.personalization;
  let board;
  try {
    board = await getScoreboard(runId, { signal: page.ctx.signal });
  } catch (err) {
    if (err.name === "AbortError") throw err;
    return { despite: [], el: h("section", { class: "approve-live", hook: "approve-live-section" }, title,
      h("p", { class: "field-error", hook: "approve-live-error" }, `The run's scoreboard could not be loaded: ${err.message}`)) };
  }
  const current = board.candidate && board.candidate.set_id === set.id;
  // A candidate a later step replaced is still proposed: the server judges it live on the
  // trials its own step did not train on (the scoreboard's earlier_candidates), as the current.
  const earlier = current ? null : (board.earlier_candidates || []).find((c) => c.set_id === set.id);
  const proof = current ? board : earlier ? { ...board, candidate: { set_id: earlier.set_id,
    version: earlier.version, step: earlier.step }, unseen: earlier.unseen, verdict: earlier.verdict,
  ready_to_sign: earlier.ready_to_sign } : null;
  const el = h("section", { class: "approve-live", hook: "approve-live-section",
    dataset: { runId: String(runId), current: String(Boolean(current)) } }, title,
  h("p", { class: "small muted" }, `Proposed by step ${step} of `, h("a", { href: `#/runs/${runId}` }, `run ${runId}`),
    ". The approved set and this candidate, against the observer's labels on the session's trials the "
    + "candidate did not train on."),
  earlier ? h("p", { class: "muted", hook: "approve-live-replaced" }, board.candidate
    ? `The run's candidate is now v${board.candidate.version} (step ${board.candidate.step}); this earlier one `
      + "is judged on the trials its own step did not train on." : "The run has no candidate now.") : null,
  proof ? liveProofView(proof, "approve-live") : h("p", { class: "muted", hook: "approve-live-stale" },
    "This set was not evaluated live."));
  return { el, despite: proof ? liveDespite(proof) : [] };
}

async function approveDialog(page, set, subject, etag, changedRows, opener, { stale = false } = {}) {
  const { ctx } = page;
  const live = set.personalization ? await liveProof(page, set) : null;
  const { password, fields } = signatureFields(ctx.user.email, "approve-password");
  // The meaning is one of the server's list (schemas/threshold_sets.SIGNATURE_MEANINGS).
  const meaning = h("select", { required: true, hook: "approve-meaning", name: "meaning" },
    MEANINGS.map((text) => h("option", { value: text }, text)));
  const error = h("p", { class: "field-error", role: "alert", hook: "approve-error" });
  const despite = [...new Set([...despiteOf(set), ...(live ? live.despite : [])])];
  const checks = despite.length ? despiteChecks(despite) : null;
  const submit = h("button", { type: "submit", class: "primary", hook: "approve-submit" },
    despite.length ? "Sign and approve despite" : "Sign and approve");
  const cancel = h("button", { type: "button", hook: "approve-cancel" }, "Cancel");
  const m = set.metrics || {};
  const form = h("form", { novalidate: true },
    h("h2", { id: "approve-title" }, `Approve v${set.version} for ${subject.code}`
      + (despite.length ? " despite its verdict" : "")),
    h("p", {}, "Re-enter your password to sign. The signature, its meaning and the time are "
      + "recorded in the audit log; the previously approved set is superseded."),
    stale ? h("p", { class: "banner warn", hook: "approve-stale", role: "alert" }, "Labels of the "
      + "trials this job used have changed since it ran: the result and the verdict below may not "
      + "match the current labels. Consider running the job again before you sign.") : null,
    verdictLine(m.offered, m.reason, "approve-verdict"),
    feelSummary(set),
    live ? live.el : null,
    changedRows.length ? h("ul", { class: "change-list", hook: "approve-changes" },
      changedRows.map((r) => h("li", {}, h("strong", {}, r.transition), ` ${num(r.old)} → ${num(r.new)} `
        + `${unitOf(r.transition)} (${r.text})`))) : null,
    fields,
    field("Meaning of the signature", meaning, "What you sign for."
      + (despite.length ? " What you confirm below is added to it." : "")),
    checks ? checks.el : null,
    error,
    h("div", { class: "actions" }, cancel, submit));
  const dialog = h("dialog", { hook: "approve-dialog", "aria-labelledby": "approve-title",
    class: "approve-dialog" }, form);
  cancel.addEventListener("click", () => dialog.close());
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    error.textContent = "";
    if (!password.value) { error.textContent = "Enter your password to sign."; password.focus(); return; }
    if (!meaning.value.trim()) { error.textContent = "Say what the signature means."; meaning.focus(); return; }
    const unticked = checks ? checks.boxes.find((box) => !box.checked) : null;
    if (unticked) {
      error.textContent = "Tick each point to confirm that you approve the set despite it.";
      unticked.focus();
      return;
    }
    const body = { password: password.value, meaning: meaning.value.trim() };
    if (checks) body.approve_despite = checks.boxes.map((box) => box.value);
    try {
      await busy(submit, "Approving…", () => api.request("POST", `/threshold-sets/${set.id}/approve`, {
        body,
        headers: { "If-Match": etag || '"0"' }, signal: ctx.signal }));
    } catch (err) {
      if (err.name === "AbortError") return;
      error.textContent = err.message;
      if (err.status === 412 || err.status === 409) {
        // The versions changed meanwhile: decide again on what is current now.
        const reload = h("button", { type: "button", hook: "approve-reload" }, "Reload the versions");
        reload.addEventListener("click", () => { dialog.close(); page.reload(); });
        error.append(" ", reload);
      }
      password.value = "";
      password.focus();
      return;
    }
    dialog.close();
    banner(`Threshold set v${set.version} of ${subject.code} is approved`
      + (despite.length ? " despite its verdict." : "."), "ok");
    await page.reload();
  });
  openDialog(page.main, dialog, opener, password);
}

function rejectDialog(page, set, subject, opener) {
  const reason = h("textarea", { required: true, maxlength: 255, rows: 3, hook: "reject-reason",
    name: "reason" });
  const error = h("p", { class: "field-error", role: "alert", hook: "reject-error" });
  const submit = h("button", { type: "submit", class: "danger", hook: "reject-submit" }, "Reject");
  const cancel = h("button", { type: "button", hook: "reject-cancel" }, "Cancel");
  const form = h("form", { novalidate: true },
    h("h2", { id: "reject-title" }, `Reject v${set.version} for ${subject.code}`),
    h("p", {}, "The set stays in the history as rejected, with your reason; the device keeps its "
      + "current thresholds."),
    field("Reason", reason, "For example “accuracy worse on stair descent”."),
    error,
    h("div", { class: "actions" }, cancel, submit));
  const dialog = h("dialog", { hook: "reject-dialog", "aria-labelledby": "reject-title" }, form);
  cancel.addEventListener("click", () => dialog.close());
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    error.textContent = "";
    if (!reason.value.trim()) { error.textContent = "Give the reason for rejecting."; reason.focus(); return; }
    try {
      await busy(submit, "Rejecting…", () => api.post(`/threshold-sets/${set.id}/reject`,
        { reason: reason.value.trim() }, page.opts));
    } catch (err) {
      if (err.name !== "AbortError") error.textContent = err.message;
      return;
    }
    dialog.close();
    banner(`Threshold set v${set.version} of ${subject.code} is rejected.`, "ok");
    await page.reload();
  });
  openDialog(page.main, dialog, opener, reason);
}

/**
 * Open the approval dialog for `set` from another page (the run page's candidate): `baseline`
 * holds the thresholds it replaces (null: unknown), `opener` gets the focus back.
 */
export function openApproval(page, { set, subject, etag, baseline, opener }) {
  const values = set.thresholds.thresholds;
  const changedRows = TRANSITIONS.map((t) => ({ transition: t, old: baseline ? baseline[t] : null,
    new: values[t], ...delta(baseline ? baseline[t] : null, values[t], unitOf(t)) }))
    .filter((r) => r.changed);
  return approveDialog(page, set, subject, etag, changedRows, opener);
}
