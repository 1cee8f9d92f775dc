// Login: email + password → session cookie (HttpOnly) and CSRF token; then where the person was going.

import * as api from "../api.js";
import { banner, field, h, replace } from "../dom.js";

export async function render(main, ctx) {
  const email = h("input", { type: "email", name: "email", autocomplete: "username", required: true,
    hook: "login-email" });
  const password = h("input", { type: "password", name: "password", required: true,
    autocomplete: "current-password", hook: "login-password" });
  const submit = h("button", { type: "submit", class: "primary", hook: "login-submit" }, "Log in");
  const error = h("p", { class: "field-error", hook: "login-error", role: "alert" });
  const form = h("form", { "aria-label": "Log in", novalidate: true },
    field("Email", email), field("Password", password), error, submit);
  if (ctx.query.expired) banner("Your session ended; log in again.", "info");
  form.addEventListener("submit", async (event) => {
    event.preventDefault();
    error.textContent = "";
    if (!email.value || !password.value) {
      error.textContent = "Enter your email and password.";
      return;
    }
    submit.disabled = true;
    submit.textContent = "Logging in…";
    try {
      const result = await api.login(email.value.trim(), password.value);
      ctx.setUser(result.user);
      const next = ctx.query.next && ctx.query.next.startsWith("#/") && !ctx.query.next.startsWith("#/login")
        ? ctx.query.next : "#/subjects";
      // a temporary or expired password: the change page first, then where the person was going
      window.location.hash = result.user.must_change_password
        ? `#/password?next=${encodeURIComponent(next)}` : next;
    } catch (err) {
      error.textContent = err.message;
      password.select();
    } finally {
      submit.disabled = false;
      submit.textContent = "Log in";
    }
  });
  replace(main, h("section", { class: "login panel" },
    h("h1", {}, "Log in to exotune"),
    h("p", { class: "muted small" }, "Subjects are shown by pseudonymous code only."),
    form));
  email.focus();
}
