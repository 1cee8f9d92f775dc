// Tuning jobs: every subject's jobs newest first (GET /tuning-jobs), narrowed by subject,
// method and status, each with its verdict on unseen trials and what the subject would feel
// (accuracy, false switches, time in a wrong mode, before → after on the trials it did not
// train on). Tick two to four to compare them side by side: the thresholds each proposes and
// the same figures, job against job, BO against grid, across runs and subjects.
// The filters and the jobs compared are in the address (#/jobs?subject=3&compare=4,7).

import * as api from "../api.js";
import { TRANSITIONS, badge, empty, field, h, replace, table, when } from "../dom.js";
import { beforeAfter } from "../tuning/results.js";
import { METHODS, PROOF_BASIS, jobBadge, methodShort, num, pairLabel, percent, secondsText, unitOf,
  verdictLine } from "../tuning/terms.js";

const PAGE = 100;
const MAX_COMPARED = 4;
const STATUSES = ["queued", "running", "succeeded", "failed", "cancelled"];

const overall = (report) => (report && report.overall) || null;
const switches = (report) => (report && report.false_switches ? report.false_switches.count : null);
const wrongS = (report) => (report && report.wrong_mode ? report.wrong_mode.s : null);

const accuracyOf = (c) => (c && c.total ? `${percent(c.accuracy)} (${c.correct}/${c.total})` : "—");
const count = (n) => (n === null || n === undefined ? "—" : String(n));

/** The verdict of a job's result in one badge (— when it has none). */
function verdictBadge(job) {
  const proof = job.result && job.result.proof;
  if (!proof) return h("span", { class: "muted" }, "—");
  return badge(proof.offered ? "offered" : "not offered", proof.offered ? "ok" : "bad");
}

/** The filter form; a change goes to the address (which draws the page again). */
function filters(ctx, subjects) {
  const q = ctx.query;
  const select = (hookName, label, options, value) => {
    const el = h("select", { hook: hookName, name: hookName },
      h("option", { value: "" }, label),
      options.map(([v, text]) => h("option", { value: String(v), selected: String(v) === String(value ?? "") }, text)));
    el.addEventListener("change", () => go());
    return el;
  };
  const subject = select("jobs-filter-subject", "every subject",
    subjects.map((s) => [s.id, s.code]), q.subject);
  const method = select("jobs-filter-method", "every method",
    Object.entries(METHODS).map(([m, meta]) => [m, meta.short]), q.method);
  const status = select("jobs-filter-status", "every status", STATUSES.map((s) => [s, s]), q.status);
  function go() {
    const next = { subject: subject.value, method: method.value, status: status.value };
    ctx.navigate("jobs", Object.fromEntries(Object.entries(next).filter(([, v]) => v)));
  }
  return h("form", { class: "row panel jobs-filters", hook: "jobs-filters", "aria-label": "Which jobs",
    onsubmit: (event) => { event.preventDefault(); go(); } },
  field("Subject", subject), field("Method", method), field("Status", status));
}

/** The side-by-side comparison of the jobs ticked (2 to 4). */
function comparison(jobs) {
  const head = h("h2", { id: "jobs-compare-title" }, "Compared");
  if (jobs.length < 2) {
    return h("section", { class: "panel", hook: "jobs-compare", "aria-labelledby": "jobs-compare-title" },
      head, h("p", { class: "muted", hook: "jobs-compare-none" },
        `Tick two to ${MAX_COMPARED} jobs in the list to compare them side by side.`));
  }
  const r = (j) => j.result || null;
  const proposed = (t) => (j) => {
    const set = r(j) && r(j).thresholds && r(j).thresholds.thresholds;
    return set ? `${num(set[t])} ${unitOf(t)}` : "—";
  };
  const rows = [
    ["Subject", (j) => j.subject_code || `subject ${j.subject_id}`],
    ["Method · pair", (j) => `${methodShort(j.method)} · ${pairLabel(j.pair)}`],
    ["Status", (j) => jobBadge(j.status)],
    ["Verdict", (j) => (r(j) && r(j).proof ? verdictLine(r(j).proof.offered, r(j).proof.reason,
      "jobs-compare-verdict") : verdictBadge(j))],
    ["Proven", (j) => (r(j) && r(j).proof ? PROOF_BASIS[r(j).proof.basis] || r(j).proof.basis : "—")],
    ...TRANSITIONS.map((t) => [`${t} proposed`, proposed(t)]),
    ["Accuracy, before → after", (j) => beforeAfter(r(j), overall, accuracyOf)],
    ["False switches, before → after", (j) => beforeAfter(r(j), switches, count)],
    ["Time in a wrong mode, before → after", (j) => beforeAfter(r(j), wrongS, secondsText)],
    ["Evaluations", (j) => (r(j) ? String(r(j).evaluations) : "—")],
    ["Best J", (j) => (r(j) && r(j).best_j !== null && r(j).best_j !== undefined
      ? Number(r(j).best_j).toPrecision(4) : "—")],
    ["Started by", (j) => j.created_by_email || "—"],
    ["Created", (j) => when(j.created_at)],
  ];
  const tbl = h("table", { class: "data jobs-compare-table", hook: "jobs-compare-table" },
    h("caption", { class: "muted small" }, "Accuracy, false switches and time in a wrong mode "
      + "are each job's own: measured on the trials it did not train on (its proof), with the "
      + "thresholds in force when it ran (before) and the ones it proposes (after)."),
    h("thead", {}, h("tr", {}, h("th", { scope: "col" }, ""), jobs.map((j) =>
      h("th", { scope: "col" }, h("a", { href: `#/jobs/${j.id}` }, `job ${j.id}`))))),
    h("tbody", {}, rows.map(([name, value]) => h("tr", { dataset: { row: name } },
      h("th", { scope: "row" }, name),
      jobs.map((j) => h("td", { dataset: { jobId: String(j.id) } }, value(j)))))));
  return h("section", { class: "panel", hook: "jobs-compare", "aria-labelledby": "jobs-compare-title" },
    head, h("div", { class: "table-scroll" }, tbl));
}

export async function render(main, ctx) {
  const { signal, query } = ctx;
  const params = { limit: PAGE };
  if (query.subject) params.subject_id = query.subject;
  if (query.method) params.method = query.method;
  if (query.status) params.status = query.status;
  const [subjects, jobs] = await Promise.all([
    api.get("/subjects", { limit: 1000 }, { signal }),
    api.get("/tuning-jobs", params, { signal }),
  ]);
  const compared = new Set(String(query.compare || "").split(",").map(Number).filter(Boolean));
  const compareSlot = h("div", { hook: "jobs-compare-slot" });

  function drawComparison() {
    replace(compareSlot, comparison(jobs.filter((j) => compared.has(j.id))));
  }

  function toggle(job, box) {
    if (box.checked && compared.size >= MAX_COMPARED) {
      box.checked = false;
      box.setCustomValidity(`Compare at most ${MAX_COMPARED} jobs: untick one first.`);
      box.reportValidity();
      return;
    }
    box.setCustomValidity("");
    if (box.checked) compared.add(job.id); else compared.delete(job.id);
    const next = { ...query, compare: [...compared].join(",") };
    if (!next.compare) delete next.compare;
    // Kept in the address without drawing the page again (a reload or a link shows the same).
    const search = new URLSearchParams(next).toString().replaceAll("%2C", ",");
    window.history.replaceState(null, "", `#/jobs${search ? `?${search}` : ""}`);
    drawComparison();
  }

  const list = jobs.length ? table([
    { label: "Compare", value: (j) => {
      const box = h("input", { type: "checkbox", hook: "jobs-compare-pick", checked: compared.has(j.id),
        "aria-label": `Compare job ${j.id}` });
      box.addEventListener("change", () => toggle(j, box));
      return box;
    } },
    { label: "Job", value: (j) => h("a", { href: `#/jobs/${j.id}`, hook: "jobs-link" }, `job ${j.id}`) },
    { label: "Subject", value: (j) => h("a", { href: `#/subjects/${j.subject_id}` },
      j.subject_code || `subject ${j.subject_id}`) },
    { label: "Method", value: (j) => methodShort(j.method) },
    { label: "Pair", value: (j) => pairLabel(j.pair) },
    { label: "Status", value: (j) => jobBadge(j.status) },
    { label: "Verdict", value: verdictBadge },
    { label: "Accuracy", value: (j) => beforeAfter(j.result, overall, accuracyOf), num: true },
    { label: "False switches", value: (j) => beforeAfter(j.result, switches, count), num: true },
    { label: "Wrong mode", value: (j) => beforeAfter(j.result, wrongS, secondsText), num: true },
    { label: "Started by", value: (j) => j.created_by_email || "—" },
    { label: "Created", value: (j) => when(j.created_at) },
  ], jobs, { hookName: "jobs-table",
    rowHook: (j) => ({ hook: "jobs-row", jobId: String(j.id), subject: j.subject_code || "",
      method: j.method, status: j.status }),
    caption: "Newest first. Accuracy, false switches and wrong-mode time: before → after on the "
      + "trials the job did not train on (its verdict's basis)." })
    : empty("No tuning jobs match", "Start one on a subject's page, or widen the filters.");

  replace(main, h("h1", {}, "Tuning jobs"),
    filters(ctx, subjects),
    h("section", { class: "panel", "aria-label": "Jobs" },
      jobs.length === PAGE ? h("p", { class: "muted small", hook: "jobs-more" },
        `The newest ${PAGE}; narrow the filters for older ones.`) : null,
      h("div", { class: "table-scroll" }, list)),
    compareSlot);
  drawComparison();
}
