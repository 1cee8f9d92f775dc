// The label outbox: every label change the observer makes is kept in this browser
// (localStorage) until the server acknowledges it, so a reload, a closed tab or a Wi-Fi drop
// loses none. One entry per label (by client_id) holds what is still to be done for it:
//   create — the POST body, until the server answers (201, or 200 for a repeat: client_id
//            makes re-sends idempotent);
//   patch  — field changes still to PATCH (an edit made before or after the create landed);
//   remove — the label is to be deleted (DELETE), or simply dropped if it was never sent.
// The entry leaves the outbox when nothing is left to do. Sending is sequential (in the order
// the presses happened) and retried with back-off while the server cannot be reached.

import * as api from "./api.js";

const STORAGE_KEY = "exotune.outbox.v1";
const BACKOFF_S = [0.5, 1, 2, 4, 8, 15, 30];
// Statuses worth trying again later: unreachable, timeouts, rate limits, server trouble.
const RETRYABLE = new Set([0, 408, 425, 429, 500, 502, 503, 504]);

let memory = [];           // used when localStorage is not available (private mode, full)
let storageProblem = null; // a sentence when the browser refuses to keep the outbox
const inflight = new Set(); // client_ids with a request on the way (this tab only)
const listeners = new Set();
let userId = null;
let running = false;
let timer = null;
let failures = 0;
let nextAttemptAt = null;
let lastError = null;
let paused = false;        // after a 401: wait for the person to log in again
let started = false;       // between start() (login) and stop() (logout)

function load() {
  try {
    const raw = window.localStorage.getItem(STORAGE_KEY);
    const parsed = raw ? JSON.parse(raw) : [];
    return Array.isArray(parsed) ? parsed : [];
  } catch {
    return memory.slice();
  }
}

function save(entries) {
  memory = entries;
  try {
    window.localStorage.setItem(STORAGE_KEY, JSON.stringify(entries));
    storageProblem = null;
  } catch {
    storageProblem = "This browser does not let exotune keep unsent labels (storage is full or "
      + "blocked): keep this page open until they are sent.";
  }
}

/** Change one entry in place (read-modify-write, so other tabs and awaits do not clobber). */
function update(clientId, change) {
  const entries = load();
  const index = entries.findIndex((e) => e.client_id === clientId);
  if (index < 0) return null;
  const next = change({ ...entries[index] });
  if (next === null) entries.splice(index, 1);
  else entries[index] = next;
  save(entries);
  return next;
}

function notify(event = { type: "changed" }) {
  for (const fn of listeners) {
    try { fn(event); } catch (err) { console.warn("outbox listener", err); }
  }
}

/** A random UUID (crypto.randomUUID needs a secure context; a clinic LAN may be plain http). */
export function uuid() {
  if (window.crypto && typeof window.crypto.randomUUID === "function") {
    try { return window.crypto.randomUUID(); } catch { /* not a secure context */ }
  }
  const b = window.crypto.getRandomValues(new Uint8Array(16));
  b[6] = (b[6] & 0x0f) | 0x40;
  b[8] = (b[8] & 0x3f) | 0x80;
  const hex = [...b].map((x) => x.toString(16).padStart(2, "0")).join("");
  return `${hex.slice(0, 8)}-${hex.slice(8, 12)}-${hex.slice(12, 16)}-${hex.slice(16, 20)}-${hex.slice(20)}`;
}

/** The outbox entries (copies), of one trial or all; each with `sending` (this tab). */
export function entries(trialId = null) {
  return load()
    .filter((e) => trialId === null || e.trial_id === trialId)
    .map((e) => ({ ...e, sending: inflight.has(e.client_id) }));
}

/** The labels of a trial to show, newest first: the server's (Map client_id → LabelOut) with
 * the outbox's changes on top; `state` is saved | pending | sending | saving | failed. */
export function labelRows(trialId, serverLabels) {
  const rows = new Map();
  const row = (label, state) => ({ client_id: label.client_id, id: label.id ?? null, mode: label.mode,
    pressed_t_s: label.pressed_t_s, latency_correction_s: label.latency_correction_s,
    label: label.id ? label : null, state, error: null });
  for (const label of serverLabels.values()) rows.set(label.client_id, row(label, "saved"));
  for (const e of entries(trialId)) {
    if (e.remove) { rows.delete(e.client_id); continue; }
    let shown;
    if (e.create) {
      shown = row({ client_id: e.client_id, mode: e.create.mode, pressed_t_s: e.create.t_s,
        latency_correction_s: e.create.latency_correction_s }, e.sending ? "sending" : "pending");
    } else {
      const base = rows.get(e.client_id) || (e.label ? row(e.label, "saved") : null);
      if (!base) continue;
      shown = { ...base, state: "saving" };
    }
    if (e.patch) {
      if (e.patch.mode) shown.mode = e.patch.mode;
      if (e.patch.t_s !== undefined) shown.pressed_t_s = e.patch.t_s;
    }
    if (e.failed) { shown.state = "failed"; shown.error = e.failed; }
    rows.set(e.client_id, shown);
  }
  return [...rows.values()]
    .map((r) => ({ ...r, corrected_t_s: r.pressed_t_s - r.latency_correction_s }))
    .sort((a, b) => b.corrected_t_s - a.corrected_t_s);
}

/** What the outbox is doing, for the status line. */
export function status() {
  const all = entries();
  const mine = all.filter((e) => e.user_id === userId);
  return {
    waiting: mine.filter((e) => !e.failed).length,
    failed: mine.filter((e) => e.failed).length,
    otherUsers: all.length - mine.length,
    sending: inflight.size > 0,
    nextAttemptAt,
    lastError,
    paused,
    storageProblem,
  };
}

/** Listen to changes (event.type: changed | acked {entry, label} | removed {entry}). */
export function subscribe(fn) {
  listeners.add(fn);
  return () => listeners.delete(fn);
}

/** Queue a new label; returns its entry (client_id, t_s, mode, latency_correction_s …). */
export function addLabel({ trialId, mode, tS, latencyCorrectionS }) {
  const entry = {
    client_id: uuid(),
    trial_id: trialId,
    user_id: userId,
    created_at_ms: Date.now(),
    create: { t_s: tS, mode, latency_correction_s: latencyCorrectionS },
    label_id: null,
    label: null,
    patch: null,
    remove: false,
    attempts: 0,
    failed: null,
  };
  const all = load();
  all.push(entry);
  save(all);
  notify();
  flush();
  return entry;
}

function ensureEntry(label, trialId) {
  const all = load();
  let entry = all.find((e) => e.client_id === label.client_id);
  if (!entry) {
    entry = {
      client_id: label.client_id, trial_id: trialId, user_id: userId, created_at_ms: Date.now(),
      create: null, label_id: label.id, label, patch: null, remove: false, attempts: 0, failed: null,
    };
    all.push(entry);
    save(all);
  }
  return entry;
}

/** Never sent (no attempt, nothing on the way): the server cannot have it. */
function unsent(entry) {
  return entry.create !== null && entry.label_id === null && entry.attempts === 0
    && !inflight.has(entry.client_id);
}

/** Change a label's mode or raw time: `label` is a server label or an outbox entry's label. */
export function editLabel(label, trialId, changes) {
  ensureEntry(label, trialId);
  update(label.client_id, (e) => {
    if (unsent(e)) e.create = { ...e.create, ...changes };
    else e.patch = { ...(e.patch || {}), ...changes };
    e.failed = null;
    return e;
  });
  notify();
  flush();
}

/** Delete a label; returns "dropped" (never sent, so only forgotten) or "queued". */
export function removeLabel(label, trialId) {
  ensureEntry(label, trialId);
  let outcome = "queued";
  update(label.client_id, (e) => {
    if (unsent(e)) {
      outcome = "dropped";
      return null;
    }
    e.remove = true;
    e.patch = null;
    e.failed = null;
    return e;
  });
  notify();
  flush();
  return outcome;
}

/** Give up on an entry the server refused (the person decided). */
export function discard(clientId) {
  update(clientId, () => null);
  notify();
}

/** Start sending the entries of `user` (at login, from any page). Idempotent: calling it
 * again for the same account while it is sending changes nothing (the back-off goes on);
 * another account switches to its entries. Entries of other accounts wait for them. */
export function start(user) {
  const id = user ? user.id : null;
  if (started && id === userId && !paused) return;
  started = true;
  userId = id;
  paused = false;
  flush();
}

/** Stop sending (at logout); the stored entries stay for the next login of their account. */
export function stop() {
  started = false;
  userId = null;
  paused = false;
  failures = 0;
  lastError = null;
  if (timer) { clearTimeout(timer); timer = null; }
  nextAttemptAt = null;
  notify();
}

/** Try now (after a press, the network coming back, or "Send now"). */
export function flush() {
  if (timer) { clearTimeout(timer); timer = null; }
  nextAttemptAt = null;
  if (!running) void run();
}

function schedule(delayS) {
  if (!started) return; // logged out while a request was on the way
  if (timer) clearTimeout(timer);
  nextAttemptAt = Date.now() + delayS * 1000;
  timer = setTimeout(() => { timer = null; nextAttemptAt = null; void run(); }, delayS * 1000);
  notify();
}

function retryable(err) {
  return err && RETRYABLE.has(err.status);
}

/** Do the next step of one entry; returns true when something was done. */
async function step(entry) {
  const id = entry.client_id;
  if (entry.create !== null && entry.label_id === null) {
    if (entry.remove && unsent(entry)) { update(id, () => null); return true; }
    update(id, (e) => ({ ...e, attempts: e.attempts + 1 }));
    inflight.add(id);
    notify();
    let label;
    try {
      label = await api.post(`/trials/${entry.trial_id}/labels`,
        { ...entry.create, client_id: id });
    } finally {
      inflight.delete(id);
    }
    update(id, (e) => {
      e.label_id = label.id;
      e.label = label;
      e.create = null;
      return e.patch || e.remove ? e : null;
    });
    notify({ type: "acked", entry: { ...entry, label_id: label.id }, label });
    return true;
  }
  if (entry.remove) {
    inflight.add(id);
    try {
      await api.del(`/labels/${entry.label_id}`);
    } catch (err) {
      if (err.status !== 404) throw err; // already gone: done
    } finally {
      inflight.delete(id);
    }
    update(id, () => null);
    notify({ type: "removed", entry });
    return true;
  }
  if (entry.patch) {
    const sent = entry.patch;
    inflight.add(id);
    let label;
    try {
      label = await api.patch(`/labels/${entry.label_id}`, sent);
    } finally {
      inflight.delete(id);
    }
    update(id, (e) => {
      e.label = label;
      // an edit made while this one was on the way is still to be sent
      if (JSON.stringify(e.patch) === JSON.stringify(sent)) e.patch = null;
      return e.patch || e.remove ? e : null;
    });
    notify({ type: "acked", entry, label });
    return true;
  }
  update(id, () => null);
  return true;
}

async function run() {
  if (running || paused || !started) return;
  running = true;
  try {
    for (;;) {
      if (!started) break;
      const next = load().find((e) => e.user_id === userId && !e.failed);
      if (!next) break;
      try {
        await step(next);
        failures = 0;
        lastError = null;
      } catch (err) {
        if (err && err.status === 401) {
          paused = true;
          lastError = err.message;
          break;
        }
        if (retryable(err) || (err && err.name === "AbortError")) {
          lastError = err.message;
          const backoff = BACKOFF_S[Math.min(failures, BACKOFF_S.length - 1)];
          failures += 1;
          const delay = Math.max(backoff * (0.8 + 0.4 * Math.random()), err.retryAfterS || 0);
          running = false;
          schedule(delay);
          return;
        }
        // refused for good (409: the client_id is taken by a different label; 404: no such
        // trial; 422): keep it visible, with the server's sentence, until the person decides
        update(next.client_id, (e) => ({ ...e, failed: err && err.message ? err.message
          : String(err) }));
        notify();
      }
    }
  } finally {
    running = false;
    notify();
  }
}

window.addEventListener("online", () => flush());
window.addEventListener("storage", (event) => {
  if (event.key === STORAGE_KEY) notify();
});
