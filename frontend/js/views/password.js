// Change password: the current one and a new one (typed twice). The server's rules decide
// (docs/api.md: at least 10 characters, not guessable); its sentence is shown as it is.
// A user whose password must be changed (reset by an admin, or expired) is sent here first.

import * as api from "../api.js";
import { field, h, replace } from "../dom.js";

const RULES = "At least 10 characters, not a common password, a pattern or a sequence, and "
  + "nothing of your email. A passphrase of three or four unrelated words is best; no digits "
  + "or symbols are needed.";

function nextPage(query) {
  const next = query.next || "";
  return next.startsWith("#/") && !next.startsWith("#/login") && !next.startsWith("#/password")
    ? next : "#/subjects";
}

function done(main, next) {
  replace(main, h("section", { class: "login panel", hook: "password-done" },
    h("h1", {}, "Password changed"),
    h("p", {}, "Use the new password from now on. Your other sessions and tokens were logged out."),
    h("p", {}, h("a", { href: next, class: "button primary", hook: "password-continue" },
      "Continue"))));
}

export async function render(main, ctx) {
  const due = Boolean(ctx.user && ctx.user.must_change_password);
  const input = (hook, autocomplete) => h("input", { type: "password", required: true,
    autocomplete, hook });
  const current = input("password-current", "current-password");
  const fresh = input("password-new", "new-password");
  const again = input("password-repeat", "new-password");
  const submit = h("button", { type: "submit", class: "primary", hook: "password-submit" },
    "Change password");
  const error = h("p", { class: "field-error", hook: "password-error", role: "alert" });
  const form = h("form", { "aria-label": "Change password", novalidate: true },
    field("Current password", current), field("New password", fresh, RULES),
    field("New password again", again), error, submit);
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    error.textContent = "";
    if (!current.value || !fresh.value) {
      error.textContent = "Enter your current password and a new one.";
      return;
    }
    if (fresh.value !== again.value) {
      error.textContent = "The two new passwords differ: type the new one twice.";
      again.select();
      return;
    }
    submit.disabled = true;
    submit.textContent = "Changing…";
    try {
      const user = await api.changePassword(current.value, fresh.value);
      ctx.setUser(user);
      done(main, nextPage(ctx.query));
    } catch (err) {
      error.textContent = err.message;
      submit.disabled = false;
      submit.textContent = "Change password";
    }
  });
  replace(main, h("section", { class: "login panel" },
    h("h1", {}, due ? "Change your password to go on" : "Change password"),
    due ? h("p", { hook: "password-due" }, "Your password must be changed before you go on: "
      + "an administrator set a temporary one, or it is older than this server allows.") : null,
    form));
  current.focus();
}
