"""Logins, sessions and bearer tokens, and the failed-login rate limit (who is calling).

What a caller may do (roles, CSRF) is decided in ``server/authz.py``.

A login creates an ``AuthToken`` row: ``kind="bearer"`` for scripts (``/auth/token``)
or ``kind="cookie"`` for browsers (``/auth/login``, with a CSRF token). Only SHA-256
digests of both tokens are stored.

Rate limit (issue 17, finding 8; counted in :mod:`.login_throttle`): failures are rows of
``login_failures`` (shared by every server process; nothing is deleted, the rows stay as the
trail). A blocked attempt does not check the password. Three limits, the longest wait wins
and is the ``Retry-After``:

* **the (email, client) pair**: ``login_max_failures`` failures of one run block that pair for
  ``login_lockout_base_s``; each further failure (one try after each wait) doubles the wait,
  up to ``login_window_s``. A run is the pair's failures since its last successful login
  from that address (``auth_tokens.client``), each less than twice ``login_window_s`` after
  the one before: that long without a failure ends it. (Counted over a sliding window, old
  failures would leave it and the doubling would start over; a run holds a persistent
  guesser to one try per window.) So a guesser at one address locks out that address, not
  the account's owner at theirs, and the owner's login does not let the guesser in.
* **the client**, whatever the emails: ``login_max_failures_per_client`` failures within the
  window block the address until fewer remain in it (a spray over many accounts).
* **the account**, from every address together: ``login_max_failures_per_account`` (50) in one
  run, with growing waits as for a pair, not ended by a successful login. The trade-off: a
  guesser with many addresses (5 each stay below the pair's limit) is slowed to one try per
  window for the whole account, but can then also keep its owner out, even at their own
  address, for as long as the guessing goes on; without it, each new address would get
  ``login_max_failures`` fresh tries. The limit is high so that one address, or a few, never
  reach it before their pairs are blocked.

Refused attempts are not one audit entry each (a flood of them took the audit chain's global
lock 100 times in 0.9 s): a block's first refusal is an ``auth.login_blocked`` entry (with the
``scope`` that blocks), the further ones only count in its ``login_refusals`` row (outside the
chain; one open row per pair, per client or per account, by a unique index), and when the
block is over the count goes into one ``auth.logins_refused`` entry
(``{"refused": n, "first": …, "last": …, "blocked_entry_id": …}``), written at the next login
of that pair that is checked, or at any login after the block has ended. So a block costs at
most two audit entries, and login_failed + login_blocked + the counts is every attempt.

A wrong password re-entered to sign an approval is a failed login too (issue 17: a stolen
session must not be a password oracle): a ``login_failures`` row for the signer's email and
client, so it counts towards the same limits. While the signer's pair, client or account is
blocked, a signature is refused (429, the password unchecked); the session it came with is
ended only when the signer's own pair is blocked, by failures made through that pair (the
wrong signatures of a stolen session at the thief's address, or logins there), not when
others' failures block the account or the address (review finding F4): then the session
stays open (:func:`signature_failed`, :func:`reserve_signature`, :class:`SignatureRefusedError`).

Second review (H2, M1–M3): every attempt (login, signature, current password) takes its
failure slot before its password is verified (:func:`.login_throttle.reserve`: checked and
inserted under a per-email and per-client lock, committed at once; given back when the
password is right), so concurrent attempts get no more checks than the limits allow. A
failure made through a session also counts for that session, which ends when its own
failures reach ``login_max_failures`` from whatever addresses. A refusal that leaves the
session open is counted as a refused login (:func:`.login_throttle.count_refusal`), not one
audit entry each. A token is valid only for the ``password_version`` it was issued against:
a login that verified the old password while it was changed keeps no live token.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Literal

from sqlalchemy import select
from sqlalchemy.orm import Session, joinedload

from ..db.base import utcnow
from ..db.models import AuthTokenRow, UserRow
from ..errors import AuthenticationError, RateLimitedError
from ..settings import Settings
from . import audit, login_throttle
from .security import (
    burn_verification,
    hash_password,
    needs_rehash,
    new_token,
    token_digest,
    verify_password,
)
from .users import get_by_email

TokenKind = Literal["bearer", "cookie"]
BAD_CREDENTIALS = "Incorrect email or password."
PASSWORD_CHANGED = "The password was changed; log in again with the new password."


@dataclass(frozen=True)
class LoginResult:
    """A successful login: the raw tokens, shown to the client once."""

    user: UserRow
    auth_token: AuthTokenRow
    token: str
    csrf_token: str | None
    expires_at: datetime


def login(
    session: Session,
    *,
    email: str,
    password: str,
    client: str,
    kind: TokenKind,
    settings: Settings,
) -> LoginResult:
    """Check an email and password and start a session (cookie) or issue a bearer token."""
    address = email.strip().lower()[:320]
    client = client[:64]
    actor = login_throttle.claimed(email)
    # The failure slot first, committed: concurrent attempts cannot all pass the check.
    taken = login_throttle.reserve(session, email=address, client=client, settings=settings)
    if isinstance(taken, login_throttle.Block):  # the password is not checked
        login_throttle.count_refusal(
            session, block=taken, email=address, client=client, actor=actor, kind=kind
        )
        raise RateLimitedError(
            f"Too many failed logins; try again in {taken.retry_after_s} seconds.",
            retry_after_s=taken.retry_after_s,
            keep_writes=True,
        )
    user = get_by_email(session, address)  # its password_version is that of this hash
    reason = _refusal(user, password)
    if reason is None:
        login_throttle.release(session, taken)
    # After the slow password check: the audit entries take the chain's lock.
    login_throttle.report_refusals(session, email=address, client=client)
    if reason is None:
        assert user is not None
        return _start(
            session, user=user, password=password, client=client, kind=kind, settings=settings
        )
    login_throttle.settle(session, taken)
    audit.record(
        session,
        actor=actor,
        action="auth.login_failed",
        entity_type="user",
        entity_id=None if user is None else user.id,
        after={"client": client, "kind": kind, "reason": reason},
    )
    raise AuthenticationError(BAD_CREDENTIALS, keep_writes=True)


def _refusal(user: UserRow | None, password: str) -> str | None:
    """Why this login fails (for the audit trail), or None: it succeeds."""
    if user is None:
        burn_verification(password)
        return "unknown email"
    if not verify_password(user.password_hash, password):
        return "wrong password"
    if not user.active:
        return "inactive user"
    return None


def _start(
    session: Session,
    *,
    user: UserRow,
    password: str,
    client: str,
    kind: TokenKind,
    settings: Settings,
) -> LoginResult:
    if needs_rehash(user.password_hash):
        user.password_hash = hash_password(password)
    token = new_token()
    csrf_token = new_token() if kind == "cookie" else None
    ttl_s = settings.session_ttl_s if kind == "cookie" else settings.token_ttl_s
    now = utcnow()
    row = AuthTokenRow(
        user_id=user.id,
        token_hash=token_digest(token),
        kind=kind,
        csrf_token_hash=None if csrf_token is None else token_digest(csrf_token),
        created_at=now,
        expires_at=now + timedelta(seconds=ttl_s),
        client=client,
        password_version=user.password_version,  # as read with the hash just verified
    )
    session.add(row)
    session.flush()
    audit.record(
        session,
        actor=user.email,
        action="auth.login",
        entity_type="user",
        entity_id=user.id,
        after={
            "client": client,
            "kind": kind,
            "auth_token_id": row.id,
            "expires_at": audit.format_time(row.expires_at),
        },
    )
    return LoginResult(user, row, token, csrf_token, row.expires_at)


def authenticate(session: Session, *, token: str, kind: TokenKind) -> AuthTokenRow:
    """The live session or bearer token for a presented token (its user loaded), or 401."""
    row = session.scalar(
        select(AuthTokenRow)
        .options(joinedload(AuthTokenRow.user))
        .where(AuthTokenRow.token_hash == token_digest(token), AuthTokenRow.kind == kind)
    )
    if row is None:
        raise AuthenticationError("This token or session is not valid; log in again.")
    if not row.user.active:  # before "logged out": deactivating revokes the tokens too
        raise AuthenticationError("This account is deactivated; ask an administrator.")
    if row.revoked_at is not None:
        raise AuthenticationError("This session was logged out; log in again.")
    if row.expires_at <= utcnow():
        raise AuthenticationError("This session has expired; log in again.")
    if row.password_version != row.user.password_version:  # issued for an older password
        raise AuthenticationError(PASSWORD_CHANGED)
    return row


def logout(session: Session, *, auth_token: AuthTokenRow, user: UserRow) -> None:
    """End a session or revoke a bearer token."""
    auth_token.revoked_at = utcnow()
    audit.record(
        session,
        actor=user.email,
        action="auth.logout",
        entity_type="user",
        entity_id=user.id,
        after={"kind": auth_token.kind, "auth_token_id": auth_token.id},
    )


def end_session(session: Session, *, auth_token: AuthTokenRow, user: UserRow, reason: str) -> None:
    """End a session or revoke a bearer token for a security reason (audited as such)."""
    auth_token.revoked_at = utcnow()
    audit.record(
        session,
        actor=user.email,
        action="auth.session_ended",
        entity_type="user",
        entity_id=user.id,
        after={"kind": auth_token.kind, "auth_token_id": auth_token.id, "reason": reason},
    )


class SignatureRefusedError(RateLimitedError):
    """A signature refused (429) while the signer's logins are blocked.

    ``session_ended``: the signer's own (email, client) pair is blocked, and the session the
    attempt came with is ended; else logins are blocked by the client's or the account's
    limit (others' failures) and the session stays open. ``scope`` names the limit.
    """

    def __init__(
        self, message: str, *, retry_after_s: int, scope: str, session_ended: bool
    ) -> None:
        super().__init__(message, retry_after_s=retry_after_s, keep_writes=True)
        self.scope, self.session_ended = scope, session_ended


_BLOCKED_ELSEWHERE = {
    "client": "Logins from this address are blocked for {s} seconds after too many failed "
    "logins from it; this session stays open: try again after that.",
    "account": "Logins to this account are blocked for {s} seconds after too many failed "
    "logins from other addresses; this session stays open: try again after that, and tell "
    "an administrator if those attempts were not yours.",
}
SESSION_SPENT = (
    "Too many wrong passwords in this session: it is ended. Log in again with your password."
)


def _refused(
    session: Session,
    *,
    block: login_throttle.Block,
    user: UserRow,
    auth_token: AuthTokenRow,
    why: str,
) -> SignatureRefusedError:
    """The signature's 429; the session is ended when its own failures or pair's block it."""
    seconds = block.retry_after_s
    ended = block.own_pair or block.own_session
    if ended:
        end_session(session, auth_token=auth_token, user=user, reason=why)
    if block.own_pair:
        message = (
            f"{why}: this session is ended, and logging in to this account from this address "
            f"is blocked for {seconds} seconds."
        )
    elif block.own_session:
        message = SESSION_SPENT
    else:
        message = _BLOCKED_ELSEWHERE[block.scope].format(s=seconds)
    return SignatureRefusedError(
        message, retry_after_s=seconds, scope=block.scope, session_ended=ended
    )


def reserve_signature(
    session: Session,
    *,
    user: UserRow,
    auth_token: AuthTokenRow,
    client: str,
    settings: Settings,
    kind: str = "signature",
) -> login_throttle.Slot:
    """Take a signature's failure slot before its password is verified (review finding H2).

    Refused (429, the password unchecked) while the signer's logins or the session are
    blocked. A refusal that ends the session is the caller's to audit (once: the session is
    over); one that leaves it open is counted as a refused login (``kind``; one
    ``auth.login_blocked`` entry per block, review finding M2). Give the slot back with
    :func:`signature_right` when the password is right; it is the failure when not.
    """
    client = client[:64]
    taken = login_throttle.reserve(
        session, email=user.email, client=client, settings=settings, auth_token_id=auth_token.id
    )
    if isinstance(taken, login_throttle.Slot):
        return taken
    refused = _refused(
        session,
        block=taken,
        user=user,
        auth_token=auth_token,
        why="Too many wrong passwords for this account",
    )
    if not refused.session_ended:
        login_throttle.count_refusal(
            session, block=taken, email=user.email, client=client, actor=user.email, kind=kind
        )
    raise refused


def signature_right(session: Session, slot: login_throttle.Slot) -> None:
    """The signature's password was right: its slot is no failure."""
    login_throttle.release(session, slot)


def signature_failed(
    session: Session,
    *,
    slot: login_throttle.Slot,
    user: UserRow,
    auth_token: AuthTokenRow,
    client: str,
    settings: Settings,
) -> int:
    """A wrong signature password (its slot is the failed login); once blocked, 429.

    Returns how many failures the signer's (email, client) pair has in its run (below the
    limit).
    """
    client = client[:64]
    login_throttle.settle(session, slot)
    block = login_throttle.check(
        session, email=user.email, client=client, settings=settings, auth_token_id=auth_token.id
    )
    if block is not None:
        raise _refused(
            session, block=block, user=user, auth_token=auth_token, why="Too many wrong passwords"
        )
    return login_throttle.pair_failures(session, email=user.email, client=client, settings=settings)
