// Audit log (admin): the hash-chained log, newest first, with filters, paging and the chain's
// verification status at the top. Filters are kept in the URL so a reload keeps them.

import * as api from "../api.js";
import { badge, empty, field, h, replace, showError, table } from "../dom.js";

const PAGE = 40;
const ENTITY_TYPES = ["user", "subject", "device", "session", "trial", "label", "threshold_set",
  "tuning_job"];
// Actions the server records (services/*: audit.record); the field also takes any other.
const ACTIONS = ["auth.login", "auth.login_failed", "auth.login_blocked", "auth.logins_refused",
  "auth.session_ended", "auth.logout", "user.created", "user.updated", "subject.created",
  "subject.updated", "device.created",
  "device.token_rotated", "device.applied", "device.document_rejected", "session.created",
  "session.ended", "trial.started", "trial.stopped", "trial.imported", "label.created",
  "label.updated", "label.deleted", "threshold_set.proposed", "threshold_set.approved",
  "threshold_set.rejected", "threshold_set.approval_refused", "tuning_job.created",
  "tuning_job.succeeded", "tuning_job.failed", "tuning_job.cancelled",
  "tuning_job.cancel_requested", "tuning_job.requeued"];
const FILTERS = ["entity_type", "entity_id", "action"];
const ROUTE_OF = { subject: "subjects", trial: "trials", tuning_job: "jobs" };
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

function entityCell(e) {
  const label = `${e.entity_type}${e.entity_id ? ` #${e.entity_id}` : ""}`;
  const route = ROUTE_OF[e.entity_type];
  if (route && e.entity_id && /^\d+$/.test(e.entity_id)) {
    return h("a", { href: `#/${route}/${e.entity_id}` }, label);
  }
  if (e.entity_type === "device") return h("a", { href: "#/devices" }, label);
  return label;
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
  { label: "Action", value: (e) => h("code", { hook: "audit-action" }, e.action) },
  { label: "Entity", value: entityCell },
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

/** The filter form and its fields, set to `filters` (an unknown entity type is kept). */
function filterForm(filters) {
  const entityType = h("select", { name: "entity_type", hook: "audit-filter-entity-type" },
    h("option", { value: "" }, "any"), ENTITY_TYPES.map((t) => h("option", { value: t }, t)));
  if (filters.entity_type && !ENTITY_TYPES.includes(filters.entity_type)) {
    entityType.append(h("option", { value: filters.entity_type }, filters.entity_type));
  }
  entityType.value = filters.entity_type;
  const entityId = h("input", { name: "entity_id", value: filters.entity_id, maxlength: 64,
    size: 8, autocomplete: "off", hook: "audit-filter-entity-id", inputmode: "numeric" });
  const action = h("input", { name: "action", value: filters.action, maxlength: 64,
    list: "audit-actions", autocomplete: "off", spellcheck: "false", hook: "audit-filter-action",
    placeholder: "e.g. subject.created" });
  const actions = h("datalist", { id: "audit-actions" }, ACTIONS.map((a) => h("option", { value: a })));
  const clear = h("button", { type: "button", hook: "audit-filter-clear" }, "Clear");
  const form = h("form", { class: "panel fleet-filters", hook: "audit-filters",
    "aria-label": "Filter the audit log" },
  h("div", { class: "row" },
    field("Entity type", entityType), field("Entity id", entityId),
    h("label", { class: "grow" }, "Action", action), actions,
    h("button", { type: "submit", class: "primary", hook: "audit-filter-apply" }, "Apply filters"),
    clear));
  return { form, entityType, entityId, action, clear };
}

/** Keep the filters in the address, so a reload keeps them. */
function setUrl(filters) {
  const search = new URLSearchParams(Object.entries(filters).filter(([, v]) => v)).toString();
  const target = `#/audit${search ? `?${search}` : ""}`;
  if (window.location.hash !== target) window.history.replaceState(null, "", target);
}

const rowHook = (e) => ({ hook: "audit-row", entryId: String(e.id), action: e.action });

/** What the list says when a first page came back empty. */
function noEntries(filters) {
  const any = FILTERS.some((k) => filters[k]);
  return empty(any ? "No audit entries match these filters"
    : "The audit log is empty", any ? "Change or clear the filters." : "Entries appear "
    + "here as people log in and change subjects, devices, labels and thresholds.");
}

export async function render(main, ctx) {
  const filters = Object.fromEntries(FILTERS.map((k) => [k, (ctx.query[k] || "").trim()]));
  let entries = 0;
  let generation = 0;
  const chain = verifyPanel(ctx);
  const { form, entityType, entityId, action, clear } = filterForm(filters);
  const count = h("p", { class: "muted small", hook: "audit-count", "aria-live": "polite" });
  const list = h("div", { hook: "audit-list" });
  const more = h("button", { type: "button", hook: "audit-load-more" }, "Load more");
  const end = h("p", { class: "muted small", hook: "audit-end" });
  let tbody = null;

  async function page(first) {
    const mine = first ? ++generation : generation;
    const found = await api.get("/audit", { ...filters, limit: PAGE, offset: first ? 0 : entries },
      { signal: ctx.signal });
    if (mine !== generation) return;
    if (first) {
      entries = 0;
      tbody = null;
      if (!found.length) {
        replace(list, noEntries(filters));
      } else {
        const tbl = table(COLUMNS, found, { hookName: "audit-table", rowHook });
        tbl.classList.add("fleet-table", "fleet-audit");
        tbody = tbl.tBodies[0];
        replace(list, tbl);
      }
    } else if (tbody) {
      const extra = table(COLUMNS, found, { rowHook });
      tbody.append(...extra.tBodies[0].rows);
    }
    entries += found.length;
    const complete = found.length < PAGE;
    more.hidden = complete;
    count.textContent = entries ? `Showing ${entries} entr${entries === 1 ? "y" : "ies"}, newest first`
      : "";
    end.textContent = complete && entries ? "End of the log." : "";
  }

  async function apply() {
    filters.entity_type = entityType.value;
    filters.entity_id = entityId.value.trim();
    filters.action = action.value.trim();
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
  form.addEventListener("submit", (event) => { event.preventDefault(); apply(); });
  clear.addEventListener("click", () => {
    entityType.value = "";
    entityId.value = "";
    action.value = "";
    apply();
  });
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
    form, count, list,
    h("div", { class: "row fleet-more" }, more, end));
  // The page is ready with its entries; the chain's verification walks the whole log and
  // fills its panel when it is done (it may take seconds on a long log).
  chain.verify();
  await page(true);
}
