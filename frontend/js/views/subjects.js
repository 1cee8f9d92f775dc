// Subjects: the landing page. Search by code (kept in the URL), the list with each subject's
// trials and approved thresholds, and (clinician and up) a form to create a pseudonymous subject.

import * as api from "../api.js";
import { accuracyBasis, accuracyText } from "../tuning/terms.js";
import { badge, empty, field, h, replace, showError, table, when } from "../dom.js";

// The server's pattern for pseudonymous codes (schemas/common.py CODE_PATTERN).
const CODE_PATTERN = /^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$/;
const CODE_RULE = "1 to 64 letters, digits, '.', '_' or '-', starting with a letter or digit";
const EXO_MODELS = [["ewalk", "eWalk"], ["autonomyo", "Autonomyo"], ["other", "Other"]];
const EXO_LABEL = Object.fromEntries(EXO_MODELS);
const SEARCH_DELAY_MS = 250;

/** Why a code is refused before it goes to the server, or null when it is well-formed. */
function codeProblem(code) {
  if (!code) return "Enter a pseudonymous code, e.g. S-014.";
  if (CODE_PATTERN.test(code)) return null;
  if (/\s/.test(code)) {
    return `A code has no spaces: use a pseudonymous code such as S-014, never a name (${CODE_RULE}).`;
  }
  if (code.length > 64) return `That code is too long: ${CODE_RULE}.`;
  return `That is not a valid code: ${CODE_RULE}.`;
}

// A contract field the server may not send yet: undefined means "not known", null means "none".
const known = (subject, name) => Object.prototype.hasOwnProperty.call(subject, name);

/** The newest trial's start (a new trial in an open session moves it), else the newest session's. */
function lastActivity(s) {
  const at = s.last_trial_at || s.last_session_at;
  if (!known(s, "last_session_at")) return "—";
  return at ? h("time", { datetime: at }, when(at)) : h("span", { class: "muted" }, "never");
}

function trials(s) {
  if (!known(s, "trial_count")) return "—";
  const labelled = known(s, "labelled_trial_count") ? s.labelled_trial_count : null;
  return h("span", { title: "trials (labelled)" }, String(s.trial_count),
    labelled === null ? null : h("span", { class: "muted" }, ` (${labelled} labelled)`));
}

function thresholds(s) {
  if (!known(s, "approved_version")) return "—";
  if (s.approved_version === null) return h("span", { class: "muted" }, "Table I defaults");
  return h("span", {}, `v${s.approved_version}`, h("span", { class: "muted" }, " approved"));
}

/** The accuracy cell's content: measuring (the list comes first), the figure, or none. */
function accuracyContent(s, measured) {
  if (!measured) return h("span", { class: "muted small", hook: "subjects-accuracy-pending" }, "measuring…");
  const text = accuracyText(s.accuracy);
  if (!text) return h("span", { class: "muted" }, s.labelled_trial_count ? "—" : "no labelled trials");
  // The basis in words under the figure: which set, over how many labelled trials.
  return h("span", { class: "fleet-accuracy" }, h("span", { hook: "subjects-accuracy" }, text),
    h("span", { class: "muted small fleet-accuracy-basis", hook: "subjects-accuracy-basis" },
      accuracyBasis(s.accuracy)));
}

function accuracy(s) {
  return h("span", { hook: "subjects-accuracy-cell", dataset: { subjectId: String(s.id) } },
    accuracyContent(s, false));
}

/** Fill the accuracy cells from a list that has them (`GET /subjects?accuracy=true`). */
function fillAccuracy(list, subjects) {
  for (const s of subjects) {
    const cell = list.querySelector(`[data-hook="subjects-accuracy-cell"][data-subject-id="${s.id}"]`);
    if (cell) replace(cell, accuracyContent(s, true));
  }
}

function status(s) {
  const n = s.proposed_count || 0;
  return n > 0 ? badge(`${n} proposal${n === 1 ? "" : "s"} awaiting approval`, "warn") : "";
}

const COLUMNS = [
  { label: "Code", value: (s) => h("a", { href: `#/subjects/${s.id}`, hook: "subjects-code-link",
    class: "fleet-code" }, s.code) },
  { label: "Exoskeleton", value: (s) => EXO_LABEL[s.exo_model] || s.exo_model },
  { label: "Last trial", value: lastActivity },
  { label: "Trials", value: trials, num: true },
  { label: "Thresholds", value: thresholds },
  { label: "Accuracy (what the device runs)", value: accuracy, num: true },
  { label: "Status", value: status },
];

/** The list's empty state: nothing matches the search (clear() clears it), or no subjects yet. */
function noSubjects(ctx, query, clear) {
  if (query) {
    const button = h("button", { type: "button", hook: "subjects-clear-search", onclick: clear },
      "Clear the search");
    return empty(`No subject matches “${query}”`,
      "Codes are matched by any part (e.g. 004). Check the code or clear the search.", button);
  }
  return empty("No subjects yet — create the first with a pseudonymous code",
    ctx.hasRole("clinician") ? "Use the form “New subject”: a code such as S-001, never a name."
      : "A clinician or admin creates subjects; they will appear here.");
}

/** The subjects table; the row of `highlight` (the subject just created) is marked. */
function subjectTable(subjects, highlight) {
  const tbl = table(COLUMNS, subjects, { hookName: "subjects-table",
    rowHook: (s) => ({ hook: "subjects-row", subjectId: String(s.id), code: s.code }),
    caption: "Pseudonymous codes only. Trials: recorded (labelled). Accuracy: labelled transitions "
      + "detected by what the device runs (the approved set, else the Table I defaults) over every "
      + "labelled trial of the subject, with its false switches and its time in a wrong mode there." });
  tbl.classList.add("fleet-table");
  if (highlight !== null) {
    const row = tbl.querySelector(`tr[data-subject-id="${highlight}"]`);
    if (row) row.classList.add("fleet-new");
  }
  return tbl;
}

/** "<code> was created." with the two next steps. */
function createdNotice(subject) {
  return h("div", { class: "panel fleet-created" },
    h("p", {}, h("strong", {}, subject.code), " was created."),
    h("div", { class: "row" },
      h("a", { class: "button primary", href: `#/live?subject=${subject.id}`,
        hook: "subjects-start-live" }, "Start live session"),
      h("a", { class: "button", href: `#/subjects/${subject.id}`,
        hook: "subjects-open-created" }, "Open subject")));
}

function readOnlyAside() {
  return h("section", { class: "panel", "aria-labelledby": "subjects-new-title" },
    h("h2", { id: "subjects-new-title" }, "New subject"),
    h("p", { hook: "subjects-create-readonly", class: "muted" },
      "As an observer you can view subjects and label trials; a clinician or admin "
      + "creates subjects."));
}

export async function render(main, ctx) {
  let query = (ctx.query.q || "").trim();
  let highlight = null; // id of the subject just created
  let pending = null;   // AbortController of the list request in flight
  let timer = null;

  const search = h("input", { type: "search", name: "q", value: query, maxlength: 64,
    autocomplete: "off", spellcheck: "false", hook: "subjects-search",
    placeholder: "e.g. SIM-004" });
  const searchForm = h("form", { role: "search", class: "fleet-search",
    "aria-label": "Search subjects" }, field("Search by code", search));
  const count = h("p", { class: "muted small fleet-count", hook: "subjects-count",
    "aria-live": "polite" });
  const list = h("div", { hook: "subjects-list" });
  const created = h("div", { hook: "subjects-created", "aria-live": "polite" });

  function setUrl() {
    const target = `#/subjects${query ? `?${new URLSearchParams({ q: query })}` : ""}`;
    // replaceState changes the address without a hashchange, so the view is not re-rendered.
    if (window.location.hash !== target) window.history.replaceState(null, "", target);
  }

  function drawList(subjects) {
    if (!subjects.length) {
      count.textContent = "";
      replace(list, noSubjects(ctx, query, () => { search.value = ""; runSearch(""); search.focus(); }));
      return;
    }
    count.textContent = `${subjects.length} subject${subjects.length === 1 ? "" : "s"}`
      + (query ? ` matching “${query}”` : "");
    replace(list, subjectTable(subjects, highlight));
  }

  async function load() {
    if (pending) pending.abort();
    const controller = new AbortController();
    pending = controller;
    const abort = () => controller.abort();
    ctx.signal.addEventListener("abort", abort, { once: true });
    list.setAttribute("aria-busy", "true");
    try {
      const asked = { q: query || undefined, limit: 1000 };
      const subjects = await api.get("/subjects", asked, { signal: controller.signal });
      if (controller !== pending) return;
      drawList(subjects);
      // The accuracy replays labelled trials (cached once measured): it follows the list.
      if (subjects.length) {
        try {
          const measured = await api.get("/subjects", { ...asked, accuracy: true }, { signal: controller.signal });
          if (controller === pending) fillAccuracy(list, measured);
        } catch (err) {
          if (err.name === "AbortError") throw err;
          list.querySelectorAll('[data-hook="subjects-accuracy-pending"]').forEach((el) => {
            el.textContent = "not measured";
            el.title = err.message;
          });
        }
      }
    } finally {
      ctx.signal.removeEventListener("abort", abort);
      if (controller === pending) {
        pending = null;
        list.removeAttribute("aria-busy");
      }
    }
  }

  async function runSearch(value) {
    clearTimeout(timer);
    query = value.trim();
    setUrl();
    try {
      await load();
    } catch (err) {
      if (err.name !== "AbortError") showError(err, "The subjects could not be loaded");
    }
  }

  search.addEventListener("input", () => {
    clearTimeout(timer);
    timer = setTimeout(() => runSearch(search.value), SEARCH_DELAY_MS);
  });
  searchForm.addEventListener("submit", (event) => {
    event.preventDefault();
    runSearch(search.value);
  });

  const aside = ctx.hasRole("clinician")
    ? createForm(ctx, async (subject) => {
      highlight = subject.id;
      if (query && !subject.code.toLowerCase().includes(query.toLowerCase())) {
        search.value = "";
        query = "";
        setUrl();
      }
      replace(created, createdNotice(subject));
      try { await load(); } catch (err) { showError(err, "The subjects could not be reloaded"); }
    })
    : readOnlyAside();

  replace(main,
    h("h1", {}, "Subjects"),
    h("div", { class: "fleet-layout" },
      h("section", { "aria-label": "Subject list", class: "fleet-main" },
        h("div", { class: "fleet-toolbar" }, searchForm, count), list,
        h("p", { class: "small muted" }, "For statistics software: ",
          h("a", { href: `${api.API}/cohort.csv`, download: "", hook: "subjects-cohort-csv" },
            "cohort CSV"),
          " (a row per subject and transition: thresholds and accuracy; docs/export.md).")),
      h("aside", { class: "fleet-aside" }, created, aside)));
  if (query) setUrl();
  await load();
  return () => {
    clearTimeout(timer);
    if (pending) pending.abort();
  };
}

function createForm(ctx, onCreated) {
  const code = h("input", { name: "code", required: true, maxlength: 64, autocomplete: "off",
    spellcheck: "false", hook: "subjects-create-code", "aria-describedby": "subjects-code-hint",
    placeholder: "e.g. S-014" });
  const model = h("select", { name: "exo_model", hook: "subjects-create-model" },
    EXO_MODELS.map(([value, label]) => h("option", { value }, label)));
  const height = h("input", { type: "number", name: "height_cm", min: 1, max: 300, step: "any",
    inputmode: "decimal", hook: "subjects-create-height" });
  const weight = h("input", { type: "number", name: "weight_kg", min: 1, max: 500, step: "any",
    inputmode: "decimal", hook: "subjects-create-weight" });
  const notes = h("textarea", { name: "notes", rows: 3, maxlength: 4000,
    hook: "subjects-create-notes", "aria-describedby": "subjects-notes-hint" });
  const error = h("p", { class: "field-error", hook: "subjects-create-error", role: "alert" });
  const submit = h("button", { type: "submit", class: "primary", hook: "subjects-create-submit" },
    "Create subject");

  const form = h("form", { class: "fleet-form", hook: "subjects-create-form", novalidate: true,
    "aria-labelledby": "subjects-new-title" },
    h("label", {}, "Code", code,
      h("span", { id: "subjects-code-hint", class: "muted small" },
        "Pseudonymous — no names. Letters, digits, '.', '_' or '-'; up to 64.")),
    field("Exoskeleton model", model),
    h("div", { class: "fleet-pair" }, field("Height (cm)", height), field("Weight (kg)", weight)),
    h("label", {}, "Notes (optional)", notes,
      h("span", { id: "subjects-notes-hint", class: "muted small" },
        "Keep identifying data out: no names, dates of birth or record numbers.")),
    error, submit);

  function invalid(control, message) {
    error.textContent = message;
    if (control) {
      control.setAttribute("aria-invalid", "true");
      control.focus();
    }
  }

  form.addEventListener("input", (event) => {
    event.target.removeAttribute("aria-invalid");
  });
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    error.textContent = "";
    const value = code.value.trim();
    const problem = codeProblem(value);
    if (problem) { invalid(code, problem); return; }
    const body = { code: value, exo_model: model.value };
    for (const [control, name, max] of [[height, "height_cm", 300], [weight, "weight_kg", 500]]) {
      if (control.value === "") continue;
      const number = Number(control.value);
      if (!Number.isFinite(number) || number <= 0 || number > max || control.validity.badInput) {
        invalid(control, `${name === "height_cm" ? "Height" : "Weight"} must be a number above 0 `
          + `and at most ${max}, or empty.`);
        return;
      }
      body[name] = number;
    }
    if (notes.value.trim()) body.notes = notes.value.trim();
    submit.disabled = true;
    submit.textContent = "Creating…";
    try {
      const subject = await api.post("/subjects", body, { signal: ctx.signal });
      form.reset();
      await onCreated(subject);
    } catch (err) {
      if (err.name === "AbortError") return;
      // 409 (code taken) and 422 (refused field) carry a readable sentence from the server.
      invalid(err.status === 409 || /code/i.test(err.message) ? code : null, err.message);
    } finally {
      submit.disabled = false;
      submit.textContent = "Create subject";
    }
  });

  return h("section", { class: "panel", "aria-labelledby": "subjects-new-title" },
    h("h2", { id: "subjects-new-title" }, "New subject"), form);
}
