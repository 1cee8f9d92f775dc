// The audit log's filters: the form (entity, action from the list the server holds, a date
// range, whether routine logins show), the address that keeps them, the API query they make
// and the export links of the filtered log (docs/api.md, "Audit log").

import { API } from "../api.js";
import { field, h } from "../dom.js";

const ENTITY_TYPES = ["user", "subject", "device", "session", "trial", "label", "threshold_set",
  "tuning_job", "personalization_run", "exploration_grant"];
// The keys of the address (#/audit?…); `logins=1` shows the routine logins.
export const FILTERS = ["entity_type", "entity_id", "action", "from", "to", "logins"];

/** The filters the address holds (strings; "" when unset). */
export function readFilters(query) {
  return Object.fromEntries(FILTERS.map((k) => [k, (query[k] || "").trim()]));
}

/** True when a filter narrows the log (the logins toggle does not count). */
export function anyFilter(filters) {
  return FILTERS.some((k) => k !== "logins" && filters[k]);
}

/** Keep the filters in the address, so a reload keeps them. */
export function setUrl(filters) {
  const search = new URLSearchParams(Object.entries(filters).filter(([, v]) => v)).toString();
  const target = `#/audit${search ? `?${search}` : ""}`;
  if (window.location.hash !== target) window.history.replaceState(null, "", target);
}

/** The start of a "YYYY-MM-DD" day in the browser's zone, `days` later, as an ISO instant. */
function dayStart(day, days = 0) {
  const [y, m, d] = day.split("-").map(Number);
  return new Date(y, m - 1, d + days).toISOString();
}

/** The API query of the filters: the days are the browser's, sent as instants. */
export function apiQuery(filters) {
  const query = { entity_type: filters.entity_type, entity_id: filters.entity_id,
    action: filters.action };
  if (filters.from) query.from = dayStart(filters.from);
  if (filters.to) query.to = dayStart(filters.to, 1);  // `to` is exclusive: through that day
  // A chosen action is shown whatever it is; otherwise routine logins only when asked for.
  if (!filters.logins && !filters.action) query.include_logins = "false";
  return query;
}

/** The address of the filtered log as a file: "csv" or "jsonl". */
export function exportHref(filters, format) {
  const query = Object.entries(apiQuery(filters)).filter(([, v]) => v);
  const search = new URLSearchParams(query).toString();
  return `${API}/audit/export.${format}${search ? `?${search}` : ""}`;
}

/** "auth.login (1,204)": an action of the list with its number of entries. */
function actionOption(action) {
  return h("option", { value: action.action },
    `${action.action} (${action.entries.toLocaleString("en")})`);
}

/** The action list: any, then the actions the log holds grouped by their noun. */
export function fillActions(select, actions, current) {
  const groups = new Map();
  for (const a of actions) {
    const noun = a.action.split(".")[0];
    if (!groups.has(noun)) groups.set(noun, []);
    groups.get(noun).push(a);
  }
  select.replaceChildren(h("option", { value: "" }, "any"),
    ...[...groups].map(([noun, list]) => h("optgroup", { label: noun }, list.map(actionOption))));
  if (current && !actions.some((a) => a.action === current)) {
    select.append(h("option", { value: current }, `${current} (none)`));
  }
  select.value = current;
}

/** The filter form and its fields, set to `filters` (an unknown entity type is kept). */
export function filterForm(filters) {
  const entityType = h("select", { name: "entity_type", hook: "audit-filter-entity-type" },
    h("option", { value: "" }, "any"), ENTITY_TYPES.map((t) => h("option", { value: t }, t)));
  if (filters.entity_type && !ENTITY_TYPES.includes(filters.entity_type)) {
    entityType.append(h("option", { value: filters.entity_type }, filters.entity_type));
  }
  entityType.value = filters.entity_type;
  const entityId = h("input", { name: "entity_id", value: filters.entity_id, maxlength: 64,
    size: 8, autocomplete: "off", hook: "audit-filter-entity-id", inputmode: "numeric" });
  const action = h("select", { name: "action", hook: "audit-filter-action" });
  fillActions(action, [], filters.action);
  const from = h("input", { type: "date", name: "from", value: filters.from,
    hook: "audit-filter-from" });
  const to = h("input", { type: "date", name: "to", value: filters.to, hook: "audit-filter-to" });
  const logins = h("input", { type: "checkbox", name: "logins", hook: "audit-show-logins",
    checked: Boolean(filters.logins) });
  const error = h("p", { class: "field-error", hook: "audit-filter-error", role: "alert" });
  const clear = h("button", { type: "button", hook: "audit-filter-clear" }, "Clear");
  const csv = h("a", { class: "button", download: "", hook: "audit-export-csv" }, "CSV");
  const jsonl = h("a", { class: "button", download: "", hook: "audit-export-jsonl" },
    "JSON lines");
  const form = h("form", { class: "panel fleet-filters", hook: "audit-filters",
    "aria-label": "Filter the audit log" },
  h("div", { class: "row" },
    field("Entity type", entityType), field("Entity id", entityId),
    h("label", { class: "grow" }, "Action", action),
    field("From", from), field("To", to),
    h("button", { type: "submit", class: "primary", hook: "audit-filter-apply" }, "Apply filters"),
    clear),
  error,
  h("div", { class: "row fleet-filters-foot" },
    h("label", { class: "inline fleet-check" }, logins, "Show logins",
      h("span", { class: "muted small" }, " (routine logins, logouts and session ends; "
        + "consecutive ones fold into one row)")),
    h("span", { class: "grow" }),
    h("span", { class: "muted small" }, "Download the filtered log, with its chain hashes:"),
    csv, jsonl));

  /** The form's values, or null (and a sentence) when the range ends before it starts. */
  function values() {
    error.textContent = "";
    if (from.value && to.value && from.value > to.value) {
      error.textContent = "The range ends before it starts: choose a 'To' day on or after 'From'.";
      return null;
    }
    return { entity_type: entityType.value, entity_id: entityId.value.trim(),
      action: action.value, from: from.value, to: to.value, logins: logins.checked ? "1" : "" };
  }

  /** Show `filters` in the fields and the export links. */
  function show(next) {
    error.textContent = "";
    entityType.value = next.entity_type;
    entityId.value = next.entity_id;
    action.value = next.action;
    from.value = next.from;
    to.value = next.to;
    logins.checked = Boolean(next.logins);
    logins.disabled = Boolean(next.action);  // a chosen action shows its entries anyway
    csv.href = exportHref(next, "csv");
    jsonl.href = exportHref(next, "jsonl");
  }
  show(filters);
  return { form, action, logins, clear, values, show };
}
