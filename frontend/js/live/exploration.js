// The live page's exploration trials (docs/frontend.md, "Exploration trials"), in the
// Personalization panel: for a clinician, "Sign candidate vN for one trial…" (the dialog is
// js/live/explore-dialog.js) while the session can take a grant; the session's grants (status,
// set, who signed and when, the trial, its chunks under the candidate and under another set)
// with Revoke; and the page's banner while its trial is an exploration trial. Nothing at all
// when the server has them off (`exploration_trials` of /auth/me). The grants are refetched
// when the panel or the page's trial changes, and every 3 s while one is pending or in force.

import * as api from "../api.js";
import { badge, busy, h, replace, table, timeOfDay, when } from "../dom.js";
import { message, recording } from "./common.js";
import { openExploreDialog } from "./explore-dialog.js";

const POLL_MS = 3000;
const CHANGED = 1e-9;
const LIVE = ["pending", "in_force"];
/** A grant's status in words, and its badge's kind (the words say it, not the colour). */
const STATUS = {
  pending: ["pending: the next trial runs it", "warn"],
  in_force: ["in force", "warn"],
  done: ["done", "ok"],
  revoked: ["revoked", "neutral"],
  expired: ["expired", "neutral"],
};

/**
 * What the candidate changes from what the device runs otherwise: the approved set now, else
 * the Table I defaults (what the run started from, as nothing was approved since).
 */
function changesOf(run, candidate, approved) {
  const before = approved ? approved.thresholds.thresholds : (run.started_from || {}).thresholds || {};
  return Object.fromEntries(Object.entries(candidate.thresholds || {})
    .filter(([t, value]) => t in before && Math.abs(value - before[t]) > CHANGED)
    .map(([t, value]) => [t, [before[t], value]]));
}

/** The exploration part (`el`, inside the run panel) and the page's banner (`banner`). */
export function createExploration(s, { signal, say, numberOf }) {
  const enabled = () => Boolean(s.user && s.user.exploration_trials);
  const clinician = () => Boolean(s.user && ["clinician", "admin"].includes(s.user.role));
  const body = h("div", { hook: "live-explore-body" });
  const el = h("section", { class: "live-explore", hook: "live-explore", hidden: true,
    "aria-labelledby": "live-explore-title" }, h("h3", { id: "live-explore-title" }, "Exploration trials"), body);
  // Always in the page (empty when no exploration trial records), so its sentence is announced.
  const banner = h("div", { class: "live-explore-banner", hook: "live-explore-banner", role: "status" });
  const e = { sessionId: null, run: null, key: "", grants: [], sets: null, etag: null, error: null,
    shown: "", timer: null, busy: false, again: null, closed: false };

  /** Load the session's grants (and, with `withSets`, the subject's sets: the candidate's status, the ETag). */
  async function load(withSets) {
    if (e.busy) { e.again = { withSets: Boolean(withSets || (e.again && e.again.withSets)) }; return; }
    e.busy = true;
    const sessionId = e.sessionId;
    const subjectId = e.run && e.run.candidate ? e.run.subject_id : null;
    try {
      if (!sessionId) {
        e.grants = [];
        e.sets = null;
      } else {
        const [grants, sets] = await Promise.all([
          api.get(`/sessions/${sessionId}/exploration-grants`, {}, { signal }),
          withSets && subjectId ? api.requestFull("GET", `/subjects/${subjectId}/threshold-sets`, { signal }) : null,
        ]);
        e.grants = grants;
        if (withSets) { e.sets = sets ? sets.data || [] : null; e.etag = sets ? sets.headers.get("etag") : null; }
      }
      e.error = null;
    } catch (err) {
      if (err.name === "AbortError" || e.closed) return;
      e.error = `The exploration grants could not be loaded: ${err.message}`;
    } finally {
      e.busy = false;
    }
    if (e.again || sessionId !== e.sessionId) {
      const again = e.again || { withSets: true };
      e.again = null;
      void load(again.withSets);
      return;
    }
    render();
    schedulePoll();
  }

  function schedulePoll() {
    clearTimeout(e.timer);
    if (e.closed || !e.grants.some((g) => LIVE.includes(g.status))) return;
    e.timer = setTimeout(() => void load(false), POLL_MS);
  }

  /** What the panel shows, as data: an unchanged state is not redrawn (Revoke keeps the focus). */
  function state() {
    const candidate = e.run && e.run.candidate;
    const set = candidate && e.sets ? e.sets.find((x) => x.id === candidate.set_id) : null;
    const active = e.grants.find((g) => LIVE.includes(g.status));
    return { sessionId: e.sessionId, clinician: clinician(), grants: e.grants, error: e.error,
      candidate: candidate ? { ...candidate, status: set ? set.status : null } : null,
      active: active ? [active.id, active.status] : null,
      recording: recording(s) && s.trial.session_id === e.sessionId ? s.trial.number : null };
  }

  function render() {
    el.hidden = !enabled() || !e.sessionId;
    renderBanner();
    if (el.hidden) { replace(body); e.shown = ""; return; }
    const now = state();
    const shown = JSON.stringify(now);
    if (shown === e.shown) return;
    e.shown = shown;
    replace(body,
      h("p", { class: "small muted" }, "An exploration trial runs a proposed set on the device for one trial only, "
        + "when the assistance depends on the mode and the candidate must really run to be judged. The device "
        + "goes back to the approved set at the trial's stop, at the time limit or when it loses the server."),
      action(now),
      e.error ? message(e.error) : null,
      grantsTable(now));
  }

  /** For a clinician: the button that signs the candidate, or why it is not offered now. */
  function action(now) {
    const note = (hookName, text) => h("p", { class: "muted small", hook: hookName }, text);
    if (!now.clinician) return note("live-explore-observer", "A clinician signs the run's candidate for one trial here.");
    const candidate = now.candidate;
    if (!candidate) return note("live-explore-no-candidate", "No candidate to sign: a step of a personalization run proposes one.");
    if (!candidate.status) return null; // the subject's sets are not loaded (the error says why)
    if (candidate.status !== "proposed") {
      return note("live-explore-not-proposed", `Candidate v${candidate.version} is ${candidate.status}: only a proposed `
        + "set is signed for one trial.");
    }
    if (now.active) {
      const [id, status] = now.active;
      return note("live-explore-busy", status === "pending" ? `Grant ${id} is pending: one at a time; revoke it `
        + "to sign another." : `Grant ${id} is in force: the next can be signed once its trial has stopped.`);
    }
    if (now.recording !== null) {
      return note("live-explore-recording", `Trial ${now.recording} is recording: stop it to sign the candidate `
        + "for the next trial.");
    }
    const sign = h("button", { type: "button", class: "primary", hook: "live-explore-sign",
      dataset: { setId: String(candidate.set_id) } }, `Sign candidate v${candidate.version} for one trial…`);
    sign.addEventListener("click", () => openDialog(candidate, sign));
    return h("div", { class: "row" }, sign, h("span", { class: "small muted" }, "Signed with your password, as an "
      + "approval is; the next trial of this session runs it, and only that one."));
  }

  function openDialog(candidate, opener) {
    const approved = (e.sets || []).find((x) => x.status === "approved");
    openExploreDialog(el.closest("main") || document.body, { user: s.user, sessionId: e.sessionId, etag: e.etag,
      signal, opener, target: { set_id: candidate.set_id, version: candidate.version,
        changed: changesOf(e.run, candidate, approved), approved: approved ? approved.version : null },
      onGranted: (grant) => {
        say(`Candidate v${grant.threshold_set_version} is signed for the next trial only (grant ${grant.id}, pending).`);
        void load(false);
      },
      onStale: () => void load(true) });
  }

  function grantsTable(now) {
    if (!now.grants.length) {
      return h("p", { class: "muted small", hook: "live-explore-none" }, "No exploration trial in this session yet.");
    }
    const revocable = (g) => now.clinician && LIVE.includes(g.status);
    const columns = [
      { label: "Status", value: (g) => h("span", {}, badge(...(STATUS[g.status] || [g.status, "neutral"])),
        g.end_reason ? h("span", { class: "small muted" }, ` ${g.end_reason}`) : null) },
      { label: "Set", value: (g) => `v${g.threshold_set_version}` },
      { label: "Signed by", value: (g) => g.granted_by_email || "—" },
      { label: "Signed", value: (g) => when(g.granted_at) },
      { label: "Trial", value: (g) => (g.trial_id ? `trial ${numberOf(g.trial_id)}`
        : h("span", { class: "muted" }, g.status === "pending" ? "the next one" : "none")) },
      { label: "Time limit", value: (g) => `${g.max_duration_s} s${g.not_after ? `, until ${timeOfDay(g.not_after)}` : ""}` },
      { label: "Chunks: candidate / other", num: true, value: (g) => `${g.chunks.exploration} / ${g.chunks.other}`
        + (g.chunks.unreported ? ` (${g.chunks.unreported} unreported)` : "") },
    ];
    if (now.clinician) {
      columns.push({ label: "", value: (g) => (revocable(g) ? h("button", { type: "button", class: "danger",
        hook: "live-explore-revoke", dataset: { grantId: String(g.id) },
        onclick: (event) => void revoke(g, event.currentTarget) }, "Revoke") : "") });
    }
    return table(columns, now.grants, { hookName: "live-explore-grants", caption: "Newest first. Chunks: the "
      + "trial's chunks the device reported under the candidate, and under another set (before it applied "
      + "the candidate, or after it went back).", rowHook: (g) => ({ grantId: String(g.id), status: g.status,
      setId: String(g.threshold_set_id), explorationChunks: String(g.chunks.exploration),
      otherChunks: String(g.chunks.other) }) });
  }

  async function revoke(grant, button) {
    try {
      await busy(button, "Revoking…", () => api.post(`/exploration-grants/${grant.id}/revoke`, undefined, { signal }));
      say(`Exploration grant ${grant.id} revoked: the device keeps the approved set.`);
      e.error = null;
    } catch (err) {
      if (err.name === "AbortError") return;
      e.error = `Grant ${grant.id} could not be revoked: ${err.message}`;
    }
    await load(false);
  }

  /** The banner while the page's trial records with a grant in force (drawn once per grant). */
  function renderBanner() {
    const g = enabled() && recording(s) ? e.grants.find((x) => x.status === "in_force" && x.trial_id === s.trial.id) : null;
    const id = g ? String(g.id) : "";
    if (banner.dataset.grantId === id) return;
    banner.dataset.grantId = id;
    banner.dataset.version = g ? String(g.threshold_set_version) : "";
    if (!g) { replace(banner); return; }
    replace(banner, h("p", {}, h("strong", {}, "Exploration trial: "),
      `candidate v${g.threshold_set_version} is running on the device for this trial only.`),
    h("p", { class: "small" }, `The device goes back to the approved set when the trial stops, `
      + `at ${timeOfDay(g.not_after)} at the latest (${g.max_duration_s} s), or if it loses the server. `
      + `Signed by ${g.granted_by_email || "?"}.`));
  }

  return {
    el, banner,
    /** The run panel shows session `sessionId` and its newest run (or none). */
    show(sessionId, run) {
      if (!enabled()) return;
      e.sessionId = sessionId;
      e.run = run;
      const key = JSON.stringify([sessionId, run && run.id, run && run.candidate && run.candidate.set_id,
        run && run.status]);
      if (key === e.key) { render(); return; }
      e.key = key;
      void load(true);
    },
    /** Fetch the grants again now (the page's trial started or stopped, the socket said hello). */
    refresh() {
      if (!enabled()) return;
      renderBanner();
      void load(false);
    },
    destroy() {
      e.closed = true;
      clearTimeout(e.timer);
    },
  };
}
