// The scoreboard of a personalization run (GET /personalization-runs/{id}/scoreboard): the
// approved set beside the run's candidate against the observer's labels, per trial and in
// total over the "unseen" trials (labelled, and not trained on by the candidate), with the
// verdict there and whether the candidate is ready to sign. The live page, the run page and the
// approval dialog show it; `prefix` names its data-hooks (`<prefix>-trials`, `<prefix>-unseen`, …).

import { badge, h, table } from "../dom.js";
import { secondsText } from "../tuning/terms.js";

const ROLE_NAMES = { approved: "approved", candidate: "candidate" };

/**
 * The set a row is about ("approved v3", "candidate v5 (step 2)", "approved (Table I defaults)").
 * A row of an earlier step's candidate (the per-trial rows keep them) is named by `earlier`
 * (set id → "v4 (step 1)") when the page knows it, else by its set id.
 */
function setName(board, role, setId, earlier = {}) {
  if (role === "candidate") {
    const c = board.candidate;
    if (c && (setId === undefined || setId === c.set_id)) {
      return `candidate v${c.version}${c.step ? ` (step ${c.step})` : ""}`;
    }
    return `earlier candidate ${earlier[setId] || `(set ${setId})`}`;
  }
  const a = board.approved || {};
  return a.version ? `approved v${a.version}` : "approved (Table I defaults)";
}

const detectedText = (r) => `${r.detected} of ${r.labelled}`;
const wrongText = (r) => `${secondsText(r.wrong_mode_s)} of ${secondsText(r.labelled_s)}`;

const MEASURES = [
  { label: "Detected", value: detectedText, num: true, key: "detected" },
  { label: "Missed", value: (r) => String(r.missed), num: true, key: "missed" },
  { label: "False switches", value: (r) => String(r.false_switches), num: true, key: "false_switches" },
  { label: "Time in a wrong mode", value: wrongText, num: true, key: "wrong_mode_s" },
];

const isEarlier = (board, r) => r.role === "candidate" && board.candidate && r.set_id !== board.candidate.set_id;

/** One row per trial × set; a trial the candidate trained on says so (it proves nothing there). */
function trialsTable(board, prefix, earlier) {
  const rows = [];
  for (const trial of board.trials || []) {
    for (const row of trial.rows || []) rows.push({ trial, ...row });
  }
  if (!rows.length) {
    return h("p", { class: "muted", hook: `${prefix}-no-trials` }, "No trial of this session is "
      + "scored yet: the scoreboard fills as trials are recorded and labelled.");
  }
  return table([
    { label: "Trial", value: (r) => h("a", { href: `#/trials/${r.trial.trial_id}` }, `Trial ${r.trial.number}`) },
    { label: "Set", value: (r) => h("span", { class: `score-role score-${r.role}` },
      setName(board, r.role, r.set_id, earlier)) },
    { label: "Labels", value: (r) => (r.trial.labelled ? "labelled" : h("span", { class: "muted" }, "not labelled yet")) },
    { label: "Trained on it", value: (r) => (r.trained_on ? badge("trained on", "warn") : "no") },
    ...MEASURES,
  ], rows, { hookName: `${prefix}-trials`, caption: "Against the observer's labels. A trial the "
    + "candidate trained on proves nothing about it; an earlier step's candidate is kept for the record.",
  rowHook: (r) => ({ trialId: String(r.trial.trial_id), role: isEarlier(board, r) ? "earlier" : r.role,
    setId: String(r.set_id ?? ""), trainedOn: String(r.trained_on) }) });
}

/** Approved vs candidate, summed over the unseen trials. */
function unseenTable(board, prefix) {
  const unseen = board.unseen || { trial_ids: [] };
  const numbers = new Map((board.trials || []).map((t) => [t.trial_id, t.number]));
  const names = (unseen.trial_ids || []).map((id) => `trial ${numbers.get(id) ?? id}`);
  const caption = names.length ? `Totals on the live trials the candidate did not train on: ${names.join(", ")}.`
    : "No labelled trial the candidate did not train on yet.";
  // (without a candidate, or an unseen trial, there is nothing to set side by side)
  const rows = board.candidate && names.length ? ["approved", "candidate"].filter((role) => unseen[role])
    .map((role) => ({ role, ...unseen[role] })) : [];
  if (!rows.length) return h("p", { class: "muted", hook: `${prefix}-unseen-none` }, caption);
  return table([
    { label: "Set", value: (r) => h("strong", { class: `score-role score-${r.role}` }, setName(board, r.role)) },
    ...MEASURES,
  ], rows, { hookName: `${prefix}-unseen`, caption, rowHook: (r) => ({ role: ROLE_NAMES[r.role],
    detected: String(r.detected), missed: String(r.missed), falseSwitches: String(r.false_switches),
    wrongModeS: String(r.wrong_mode_s) }) });
}

/** What signing must weigh: ready to sign, or each regression it would be approved despite. */
export function verdictPart(board, prefix) {
  const v = board.verdict;
  const ready = Boolean(board.ready_to_sign);
  const el = h("div", { class: `score-verdict ${ready ? "ready" : "not-ready"}`, hook: `${prefix}-verdict`,
    dataset: { ready: String(ready) } },
  badge(ready ? "ready to sign" : "not ready to sign", ready ? "ok" : "bad"), " ",
  h("span", { hook: `${prefix}-reason` }, v ? v.reason : board.candidate
    ? "No verdict yet: no labelled trial the candidate did not train on."
    : "No candidate yet: the run proposes one when a trial's labels are done."));
  if (v && (v.regressions || []).length) {
    el.append(h("ul", { hook: `${prefix}-regressions` }, v.regressions.map((r) => h("li", {}, r))));
  }
  return el;
}

/** Names of a run's earlier candidates by set id: "(step 1)", or "v4 (step 1)" with `versionOf`. */
export function earlierNames(run, versionOf = () => null) {
  return Object.fromEntries((run.steps || []).filter((st) => st.set_id).map((st) => {
    const version = versionOf(st.set_id);
    return [st.set_id, `${version ? `v${version} ` : ""}(step ${st.number})`];
  }));
}

/** The whole scoreboard: the verdict, the unseen totals, then per trial (`earlier`: see setName). */
export function scoreboardView(board, prefix, { earlier = {} } = {}) {
  return h("div", { class: "scoreboard", hook: prefix, dataset: { runId: String(board.run_id),
    ready: String(Boolean(board.ready_to_sign)),
    candidateSetId: board.candidate ? String(board.candidate.set_id) : "" } },
  verdictPart(board, prefix),
  unseenTable(board, prefix),
  h("details", { class: "score-details", open: true },
    h("summary", {}, "Per trial"),
    trialsTable(board, prefix, earlier)));
}

/** The proof a signature weighs: the verdict and the unseen totals (the approval dialog's part). */
export function liveProofView(board, prefix) {
  return h("div", { class: "scoreboard", hook: prefix, dataset: { runId: String(board.run_id),
    ready: String(Boolean(board.ready_to_sign)) } },
  verdictPart(board, prefix), unseenTable(board, prefix));
}

/** How an approval names a regression of the live verdict (services/approvals.LIVE_PREFIX). */
export const LIVE_PREFIX = "live: ";

/** What approving the candidate must confirm from the live verdict: each regression, named
 * "live: …" (the server asks for exactly these, beside the job verdict's). */
export function liveDespite(board) {
  const v = board && board.verdict;
  return v ? (v.regressions || []).map((r) => LIVE_PREFIX + r) : [];
}
