// Audit log (admin): the hash-chained log, newest first, with filters (audit/filters.js), paging
// and the chain's verification status at the top. Each entry names the subject it concerns (the
// server resolves it) and links to its page; routine logins are hidden unless asked for, and
// then consecutive ones fold into one row. Filters are kept in the URL so a reload keeps them.

import * as api from "../api.js";
import { badge, empty, h, replace, showError, table } from "../dom.js";
import { anyFilter, apiQuery, fillActions, filterForm, readFilters, setUrl }
  from "../audit/filters.js";

const PAGE = 40;
// Routine login entries (GET /audit/actions marks them `login`); folded when shown.
const LOGINS = new Set(["auth.login", "auth.logout", "auth.session_ended"]);
// Fields that say most about an entry, shown first in its one-line summary.
const FIRST_KEYS = ["code", "serial", "email", "role", "status", "version", "mode", "method",
  "pair", "number", "reason", "subject_id"];

/** "2026-12-14 18:07:09" in the browser's zone. */
function stamp(iso) {
  const d = new Date(iso);
  const pad = (n) => String(n).padStart(2, "0");
  return `${d.getFullYear()}-${pad(d.getMonth() + 1)}-${pad(d.getDate())} `
    + `${pad(d.getHours())}:${pad(d.getMinutes())}:${pad(d.getSeconds())}`;
}

function show(value) {
  if (value === undefined) return "∅";
  if (value === null) return "null";
  if (typeof value === "string") return value;
  return JSON.stringify(value);
}

function clip(text, n = 48) {
  return text.length > n ? `${text.slice(0, n - 1)}…` : text;
}

/** Top-level fields that differ between before and after: [{key, before, after}]. */
function diff(before, after) {
  const keys = [...new Set([...Object.keys(before || {}), ...Object.keys(after || {})])].sort();
  return keys.map((key) => ({ key, before: before ? before[key] : undefined,
    after: after ? after[key] : undefined }))
    .filter((c) => JSON.stringify(c.before) !== JSON.stringify(c.after));
}

function actorCell(e) {
  const [kind, ...rest] = e.actor.split(":");
  if ((kind === "system" || kind === "device") && !e.actor.includes("@")) {
    return h("span", {}, badge(kind, "neutral"), rest.length ? " " : null,
      rest.length ? h("span", { class: "fleet-code" }, rest.join(":")) : null);
  }
  // An email wraps before its "@" (and after its dots) rather than mid-word (issue 20 #10).
  const parts = e.actor.split(/(?=@)|(?<=\.)/);
  return h("span", { class: "fleet-actor" },
    parts.flatMap((part, i) => (i ? [h("wbr"), part] : [part])));
}

/** The action, which may wrap after its dots and underscores (never mid-word). */
function actionCell(e) {
  const parts = e.action.split(/(?<=[._])/);
  return h("code", { hook: "audit-action" },
    parts.flatMap((part, i) => (i ? [h("wbr"), part] : [part])));
}

/** The page of what an entry concerns, or null: the server gives its subject, trial and job. */
function entityHref(e) {
  const id = e.entity_id && /^\d+$/.test(e.entity_id) ? e.entity_id : null;
  const subject = e.subject_id ? `#/subjects/${e.subject_id}` : null;
  switch (e.entity_type) {
    case "subject": return id ? `#/subjects/${id}` : null;
    case "trial": case "label": return e.trial_id ? `#/trials/${e.trial_id}` : null;
    case "tuning_job": return id ? `#/jobs/${id}` : null;
    case "threshold_set": return e.tuning_job_id ? `#/jobs/${e.tuning_job_id}` : subject;
    case "personalization_run": return id ? `#/runs/${id}` : null;
    case "exploration_grant": return e.trial_id ? `#/trials/${e.trial_id}` : subject;
    case "session": return subject;
    case "device": return "#/devices";
    default: return null;
  }
}

function entityCell(e) {
  const label = `${e.entity_type}${e.entity_id ? ` #${e.entity_id}` : ""}`;
  const href = entityHref(e);
  return href ? h("a", { href, hook: "audit-entity" }, label)
    : h("span", { hook: "audit-entity" }, label);
}

/** The subject's pseudonymous code, linked to its page; "—" for users and devices. */
function subjectCell(e) {
  if (!e.subject_code) return h("span", { class: "muted" }, "—");
  return h("a", { href: `#/subjects/${e.subject_id}`, class: "fleet-code", hook: "audit-subject" },
    e.subject_code);
}

function changeCell(e) {
  const changes = diff(e.before, e.after);
  if (!changes.length && !e.before && !e.after) return h("span", { class: "muted" }, "—");
  let summary;
  const rank = (key) => (FIRST_KEYS.includes(key) ? FIRST_KEYS.indexOf(key) : FIRST_KEYS.length);
  const andMore = (n) => (n > 0 ? ` +${n} more` : "");
  if (!e.before) {
    const shown = [...changes].sort((a, b) => rank(a.key) - rank(b.key)).slice(0, 2);
    summary = shown.map((c) => `${c.key}=${clip(show(c.after), 28)}`).join(", ")
      + andMore(changes.length - shown.length);
  } else if (!changes.length) {
    summary = "no field changed";
  } else {
    summary = changes.slice(0, 2).map((c) =>
      `${c.key}: ${clip(show(c.before), 24)} → ${clip(show(c.after), 24)}`).join("; ")
      + andMore(changes.length - 2);
  }
  const rows = changes.map((c) => h("tr", {},
    h("th", { scope: "row" }, c.key),
    e.before ? h("td", { class: "fleet-before" }, h("code", {}, show(c.before))) : null,
    h("td", { class: "fleet-after" }, h("code", {}, show(c.after)))));
  return h("details", { class: "fleet-diff", hook: "audit-diff" },
    h("summary", { hook: "audit-diff-summary" }, summary),
    rows.length ? h("table", { class: "fleet-diff-table", hook: "audit-diff-table" },
      h("thead", {}, h("tr", {}, h("th", { scope: "col" }, "field"),
        e.before ? h("th", { scope: "col" }, "before") : null,
        h("th", { scope: "col" }, e.before ? "after" : "value"))),
      h("tbody", {}, rows)) : null,
    h("p", { class: "muted small fleet-hash" }, `entry ${e.id} · hash ${e.hash.slice(0, 16)}… `
      + `· previous ${e.prev_hash.slice(0, 16)}…`));
}

const COLUMNS = [
  { label: "Time", value: (e) => h("time", { datetime: e.at, class: "fleet-time" }, stamp(e.at)) },
  { label: "Actor", value: actorCell },
  { label: "Action", value: actionCell },
  { label: "Entity", value: entityCell },
  { label: "Subject", value: subjectCell },
  { label: "Change (before → after)", value: changeCell },
];

/** The chain's verification status (`el`); verify() checks the chain again. */
function verifyPanel(ctx) {
  const verifyStatus = h("div", { hook: "audit-verify-status", class: "fleet-verify-status",
    "aria-live": "polite" });
  const verifyAgain = h("button", { type: "button", hook: "audit-verify-again" }, "Verify again");

  async function verify() {
    replace(verifyStatus, h("span", { class: "muted" }, "Verifying the chain…"));
    try {
      const result = await api.get("/audit/verify", {}, { signal: ctx.signal });
      replace(verifyStatus, result.ok ? chainIntact(result) : chainBroken(result));
    } catch (err) {
      if (err.name === "AbortError") return;
      replace(verifyStatus, err.status === 404
        ? h("span", { class: "muted", hook: "audit-verify-unavailable" },
          "Chain verification is not available on this server.")
        : h("span", { class: "field-error", hook: "audit-verify-error" },
          `The chain could not be verified: ${err.message}`));
    }
  }
  verifyAgain.addEventListener("click", async () => {
    verifyAgain.disabled = true;
    try { await verify(); } finally { verifyAgain.disabled = false; }
  });

  const el = h("section", { class: "panel fleet-verify", hook: "audit-verify",
    "aria-label": "Chain verification" },
  h("div", { class: "row", style: { alignItems: "center" } },
    h("div", { class: "grow" }, verifyStatus), verifyAgain),
  h("p", { class: "muted small" }, "Each entry carries the hash of the one before it; "
    + "verifying recomputes every hash from the first entry on."));
  return { el, verify };
}

function chainIntact(result) {
  return [h("span", { class: "badge ok fleet-big-badge", hook: "audit-verify-ok",
    title: result.detail || null }, `✓ Chain verified: ${result.entries} entries intact`),
  h("span", { class: "muted small" }, ` · checked ${stamp(new Date().toISOString())}`)];
}

function chainBroken(result) {
  return h("div", { class: "fleet-alarm", hook: "audit-verify-broken",
    role: "alert" }, h("strong", {}, "⚠ The audit chain is broken."),
  h("p", { hook: "audit-verify-detail" }, result.detail || "An entry does not match its hash."),
  h("p", { class: "small" }, "Entries may have been changed or removed outside exotune: "
    + "keep a copy of the database and investigate before trusting this log."));
}

const rowHook = (e) => ({ hook: "audit-row", entryId: String(e.id), action: e.action });

/** What the list says when a first page came back empty. */
function noEntries(filters) {
  const any = anyFilter(filters);
  const hidden = !filters.logins && !filters.action;
  return empty(any ? "No audit entries match these filters"
    : "No audit entries to show", any ? "Change or clear the filters." : "Entries appear "
    + "here as people change subjects, devices, labels and thresholds"
    + `${hidden ? "; tick Show logins to see the logins" : ""}.`);
}

/** "9 auth.login, 3 auth.logout": what a run of login entries holds. */
function tally(entries) {
  const counts = new Map();
  for (const e of entries) counts.set(e.action, (counts.get(e.action) || 0) + 1);
  return [...counts].map(([action, n]) => `${n} ${action}`).join(", ");
}

/** "ana@…, ben@… and 2 others": who a run of login entries is by. */
function actors(entries) {
  const names = [...new Set(entries.map((e) => e.actor))];
  const shown = names.slice(0, 3).join(", ");
  const others = names.length - 3;
  return others > 0 ? `${shown} and ${others} other${others === 1 ? "" : "s"}` : shown;
}

/** One row standing for consecutive login entries, which it shows or hides on a click. */
function loginFold(columns) {
  const run = [];
  let open = false;
  const when = h("td", { class: "fleet-time" });
  const what = h("span", { hook: "audit-fold-summary" });
  const toggle = h("button", { type: "button", class: "fleet-fold-toggle",
    hook: "audit-fold-toggle", "aria-expanded": "false" });
  const row = h("tr", { class: "fleet-fold", hook: "audit-fold" }, when,
    h("td", { colspan: String(columns - 1) }, what, " ", toggle));

  function update() {
    const newest = run[0].entry.at;
    const oldest = run[run.length - 1].entry.at;
    replace(when, stamp(newest), newest === oldest ? null : h("br"),
      newest === oldest ? null : h("span", { class: "muted" }, `back to ${stamp(oldest)}`));
    row.dataset.count = String(run.length);
    what.textContent = `${run.length} logins by ${actors(run.map((r) => r.entry))} `
      + `(${tally(run.map((r) => r.entry))})`;
    toggle.textContent = open ? "Hide them" : `Show the ${run.length}`;
    toggle.setAttribute("aria-expanded", String(open));
    for (const r of run) r.tr.hidden = !open;
  }
  toggle.addEventListener("click", () => { open = !open; update(); });
  return {
    row,
    add(entry, tr) {
      tr.classList.add("fleet-folded");
      run.push({ entry, tr });
      update();
    },
  };
}

/** Appends entries to a table body, folding consecutive logins (across pages too). */
function entryWriter(tbody, { fold }) {
  let run = [];  // the trailing login entries: [{entry, tr}]
  let folded = null;
  return (entries) => {
    const rows = table(COLUMNS, entries, { rowHook }).tBodies[0].rows;
    [...rows].forEach((tr, i) => {
      const entry = entries[i];
      tbody.append(tr);
      if (!fold || !LOGINS.has(entry.action)) {
        run = [];
        folded = null;
        return;
      }
      run.push({ entry, tr });
      if (folded) {
        folded.add(entry, tr);
      } else if (run.length === 2) {
        folded = loginFold(COLUMNS.length);
        run[0].tr.before(folded.row);
        for (const r of run) folded.add(r.entry, r.tr);
      }
    });
  };
}

export async function render(main, ctx) {
  let filters = readFilters(ctx.query);
  let entries = 0;
  let generation = 0;
  let write = null;
  const chain = verifyPanel(ctx);
  const form = filterForm(filters);
  const count = h("p", { class: "muted small", hook: "audit-count", "aria-live": "polite" });
  const list = h("div", { hook: "audit-list" });
  const more = h("button", { type: "button", hook: "audit-load-more" }, "Load more");
  const end = h("p", { class: "muted small", hook: "audit-end" });

  async function loadActions() {
    const actions = await api.get("/audit/actions", {}, { signal: ctx.signal });
    for (const a of actions) if (a.login) LOGINS.add(a.action);
    fillActions(form.action, actions, filters.action);
  }

  async function page(first) {
    const mine = first ? ++generation : generation;
    const found = await api.get("/audit", { ...apiQuery(filters), limit: PAGE,
      offset: first ? 0 : entries }, { signal: ctx.signal });
    if (mine !== generation) return;
    if (first) {
      entries = 0;
      write = null;
      if (!found.length) {
        replace(list, noEntries(filters));
      } else {
        const tbl = table(COLUMNS, [], { hookName: "audit-table" });
        tbl.classList.add("fleet-table", "fleet-audit");
        write = entryWriter(tbl.tBodies[0], { fold: Boolean(filters.logins) && !filters.action });
        replace(list, tbl);
      }
    }
    if (write) write(found);
    entries += found.length;
    const complete = found.length < PAGE;
    more.hidden = complete;
    const hidden = !filters.logins && !filters.action ? " (routine logins hidden)" : "";
    count.textContent = entries
      ? `Showing ${entries} entr${entries === 1 ? "y" : "ies"}, newest first${hidden}` : "";
    end.textContent = complete && entries ? "End of the log." : "";
  }

  async function apply(next) {
    filters = next;
    form.show(filters);
    setUrl(filters);
    list.setAttribute("aria-busy", "true");
    try {
      await page(true);
    } catch (err) {
      showError(err, "The audit log could not be loaded");
    } finally {
      list.removeAttribute("aria-busy");
    }
  }
  form.form.addEventListener("submit", (event) => {
    event.preventDefault();
    const next = form.values();
    if (next) apply(next);
  });
  form.logins.addEventListener("change", () => {
    const next = form.values();
    if (next) apply(next);
  });
  form.clear.addEventListener("click", () => apply(readFilters({})));
  more.addEventListener("click", async () => {
    more.disabled = true;
    more.textContent = "Loading…";
    try {
      await page(false);
    } catch (err) {
      showError(err, "More entries could not be loaded");
    } finally {
      more.disabled = false;
      more.textContent = "Load more";
    }
  });

  replace(main,
    h("div", { class: "fleet-head" }, h("h1", {}, "Audit log")),
    chain.el,
    form.form, count, list,
    h("div", { class: "row fleet-more" }, more, end));
  // The page is ready with its entries; the chain's verification walks the whole log and
  // fills its panel when it is done (it may take seconds on a long log).
  chain.verify();
  await Promise.all([loadActions(), page(true)]);
}
