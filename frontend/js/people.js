// Who a user id is, for pages that show who proposed, decided or created something.

import * as api from "./api.js";

/**
 * Who a user id is, where the API gave no email with it: an admin can list users, anyone knows
 * themself. Returns a function id → text.
 */
export async function people(ctx) {
  const names = new Map();
  if (ctx.user) names.set(ctx.user.id, ctx.user.email);
  if (ctx.hasRole("admin")) {
    try {
      for (const u of await api.get("/users", {}, { signal: ctx.signal })) names.set(u.id, u.email);
    } catch (err) {
      if (err.name === "AbortError") throw err;
    }
  }
  return (id) => (id === null || id === undefined ? "system" : names.get(id) || `user #${id}`);
}
