// The page shell: who is logged in, role-dependent navigation, and the #/… router.
// Each view module exports render(main, ctx) and may return a cleanup function; ctx.signal
// aborts when the person leaves the view, so its requests, streams and timers stop.

import * as api from "./api.js";
import { clearBanners, h, hook, replace, showError } from "./dom.js";
import * as outbox from "./outbox.js";

const ROLE_RANK = { observer: 0, clinician: 1, admin: 2 };

// [pattern, view module, least role, nav label]
const ROUTES = [
  [/^login$/, "login", null, null],
  [/^subjects$/, "subjects", "observer", "Subjects"],
  [/^subjects\/(\d+)$/, "subject", "observer", null],
  [/^live$/, "live", "observer", "Live session"],
  [/^trials\/(\d+)$/, "trial", "observer", null],
  [/^jobs$/, "jobs", "observer", "Tuning jobs"],
  [/^jobs\/(\d+)$/, "job", "observer", null],
  [/^runs\/(\d+)$/, "run", "observer", null],
  [/^devices$/, "devices", "observer", "Devices"],
  [/^audit$/, "audit", "admin", "Audit log"],
  [/^password$/, "password", "observer", null],
];
const NAV = [["subjects", "Subjects"], ["live", "Live session"], ["jobs", "Tuning jobs"], ["devices", "Devices"],
  ["audit", "Audit log", "admin"]];

export const state = { user: null };

/** True when the logged-in user must change their password before anything else. */
function passwordDue() {
  return Boolean(state.user && state.user.must_change_password);
}

/** Who is logged in now; unsent labels are sent from any page once the password is current. */
function setUser(user) {
  state.user = user;
  if (!passwordDue()) outbox.start(user);
}

/** True when the logged-in user has at least this role. */
export function hasRole(role) {
  return state.user !== null && ROLE_RANK[state.user.role] >= ROLE_RANK[role];
}

/** Go to a view: navigate("subjects/3") or navigate("live", {subject: 3}). */
export function navigate(path, query = {}) {
  const search = new URLSearchParams(Object.entries(query).filter(([, v]) => v !== undefined
    && v !== null && v !== "")).toString();
  const target = `#/${path}${search ? `?${search}` : ""}`;
  if (window.location.hash === target) route();
  else window.location.hash = target;
}

function parseHash() {
  const raw = window.location.hash.replace(/^#\/?/, "");
  const [path, search = ""] = raw.split("?");
  return { path: path || "subjects", query: Object.fromEntries(new URLSearchParams(search)) };
}

function renderChrome(current) {
  const nav = hook("nav");
  const who = hook("who");
  if (!state.user) {
    replace(nav);
    replace(who);
    return;
  }
  const links = passwordDue() ? [] : NAV.filter(([, , role]) => !role || hasRole(role));
  replace(nav, links.map(([path, label]) =>
    h("a", { href: `#/${path}`, hook: `nav-${path}`,
      "aria-current": current.startsWith(path) ? "page" : null }, label)));
  const out = h("button", { type: "button", hook: "logout" }, "Log out");
  out.addEventListener("click", async () => {
    try { await api.logout(); } catch (err) { if (err.status !== 401) showError(err); }
    outbox.stop(); // unsent labels stay stored for the next login of their account
    state.user = null;
    navigate("login");
  });
  const password = h("a", { href: "#/password", hook: "change-password",
    "aria-current": current === "password" ? "page" : null }, "Change password");
  replace(who, h("span", { hook: "whoami" }, state.user.email), " ",
    h("span", { class: "role badge neutral", hook: "whoami-role",
      style: { color: "inherit" } }, state.user.role), password, out);
}

let active = null; // {controller, cleanup}

async function route() {
  const { path, query } = parseHash();
  const main = hook("main");
  if (active) {
    active.controller.abort();
    try { if (active.cleanup) active.cleanup(); } catch (err) { console.warn(err); }
    active = null;
  }
  clearBanners();
  if (!state.user && path !== "login") {
    const asked = window.location.hash; // where they were going, before the check
    try {
      setUser(await api.me());
    } catch (err) {
      if (err.status !== 401) showError(err, "Could not check who is logged in");
      const next = asked && !asked.startsWith("#/login") ? asked : "";
      window.location.hash = `#/login${next ? `?next=${encodeURIComponent(next)}` : ""}`;
      return;
    }
  }
  if (passwordDue() && path !== "password" && path !== "login") {
    // the server answers 403 to everything else until the password is changed
    const next = window.location.hash ? `?next=${encodeURIComponent(window.location.hash)}` : "";
    window.location.hash = `#/password${next}`;
    return;
  }
  const found = ROUTES.find(([pattern]) => pattern.test(path));
  renderChrome(path);
  if (!found) {
    replace(main, h("h1", {}, "Page not found"),
      h("p", {}, "There is no page at this address. ", h("a", { href: "#/subjects" }, "Go to the subjects.")));
    return;
  }
  const [pattern, viewName, role] = found;
  if (role && !hasRole(role)) {
    replace(main, h("h1", {}, "Not available for your role"),
      h("p", {}, `This page is for the ${role} role and above; you are logged in as ${state.user.role}.`));
    return;
  }
  const controller = new AbortController();
  active = { controller, cleanup: null };
  replace(main, h("p", { class: "loading" }, "Loading…"));
  main.dataset.view = viewName;
  delete main.dataset.ready; // set again when this view has rendered
  try {
    const view = await import(`./views/${viewName}.js`);
    const params = path.match(pattern).slice(1);
    const cleanup = await view.render(main, {
      params, query, signal: controller.signal, user: state.user, navigate, hasRole,
      setUser: (user) => { setUser(user); renderChrome(path); },
    });
    if (!active || active.controller !== controller) {
      // A newer route took over while this view rendered: the page shown is that one's (a
      // late subjects list said "ready" over a trial review opened meanwhile).
      try { if (cleanup) cleanup(); } catch (err) { console.warn(err); }
      return;
    }
    active.cleanup = cleanup || null;
    main.dataset.ready = viewName;
  } catch (err) {
    if (controller.signal.aborted) return;
    replace(main, h("h1", {}, "This page could not be shown"),
      h("p", { hook: "view-error" }, err && err.message ? err.message : String(err)),
      h("p", {}, h("button", { type: "button", onclick: () => route() }, "Try again")));
  }
}

window.addEventListener("hashchange", route);
window.addEventListener("exotune:unauthorized", () => {
  // Nobody was logged in (a first visit): route() sends them to the login page, not "expired".
  if (parseHash().path === "login" || !state.user) return;
  state.user = null;
  navigate("login", { next: window.location.hash, expired: 1 });
});
route();
