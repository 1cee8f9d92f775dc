"""Logins, sessions and bearer tokens, and the failed-login rate limit (who is calling).

What a caller may do (roles, CSRF) is decided in ``server/authz.py``.

A login creates an ``AuthToken`` row: ``kind="bearer"`` for scripts (``/auth/token``)
or ``kind="cookie"`` for browsers (``/auth/login``, with a CSRF token). Only SHA-256
digests of both tokens are stored.

Rate limit: failures are rows of ``login_failures`` (shared by every server process).
An email is blocked after ``login_max_failures`` failures within ``login_window_s``
counted since that user's last successful login (nothing is deleted: the rows stay as
the trail); a client address after ``login_max_failures_per_client`` failures in the
window, whatever the emails. A blocked attempt does not check the password.

A wrong password re-entered to sign an approval is a failed login too (issue 17: a stolen
session must not be a password oracle): it is a row of ``login_failures`` for the signer's
email and client, so it counts towards the same limits; the failure that reaches
``login_max_failures`` ends the session it came with (and any later attempt through another
of the user's sessions while the email is blocked), and the account's logins are blocked
until the window has passed (:func:`signature_failed`, :func:`signature_blocked`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Literal

from sqlalchemy import func, select
from sqlalchemy.orm import Session, joinedload

from ..db.base import utcnow
from ..db.models import AuthTokenRow, LoginFailureRow, UserRow
from ..errors import AuthenticationError, InvalidInputError, RateLimitedError
from ..settings import Settings
from . import audit
from .security import (
    burn_verification,
    hash_password,
    needs_rehash,
    new_token,
    token_digest,
    verify_password,
)
from .users import get_by_email, normalize_email

TokenKind = Literal["bearer", "cookie"]
BAD_CREDENTIALS = "Incorrect email or password."


@dataclass(frozen=True)
class LoginResult:
    """A successful login: the raw tokens, shown to the client once."""

    user: UserRow
    auth_token: AuthTokenRow
    token: str
    csrf_token: str | None
    expires_at: datetime


def _claimed(email: str) -> str:
    """An email as typed, for the audit trail only if it looks like one (not a pasted password)."""
    try:
        return normalize_email(email)
    except InvalidInputError:
        return "anonymous"


def _retry_after_s(times: list[datetime], limit: int, window_s: int, now: datetime) -> int | None:
    """Seconds until fewer than ``limit`` of these failures are inside the window."""
    if len(times) < limit:
        return None
    times = sorted(times)
    release = times[len(times) - limit] + timedelta(seconds=window_s)
    return max(1, math.ceil((release - now).total_seconds()))


def _blocked_for_s(session: Session, *, email: str, client: str, settings: Settings) -> int | None:
    now = utcnow()
    since = now - timedelta(seconds=settings.login_window_s)
    last_success = session.scalar(
        select(func.max(AuthTokenRow.created_at)).join(UserRow).where(UserRow.email == email)
    )
    email_since = max(since, last_success) if last_success is not None else since
    by_email = list(
        session.scalars(
            select(LoginFailureRow.at).where(
                LoginFailureRow.email == email, LoginFailureRow.at > email_since
            )
        )
    )
    by_client = list(
        session.scalars(
            select(LoginFailureRow.at).where(
                LoginFailureRow.client == client, LoginFailureRow.at > since
            )
        )
    )
    waits = [
        _retry_after_s(by_email, settings.login_max_failures, settings.login_window_s, now),
        _retry_after_s(
            by_client, settings.login_max_failures_per_client, settings.login_window_s, now
        ),
    ]
    blocked = [w for w in waits if w is not None]
    return max(blocked) if blocked else None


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
    retry_after = _blocked_for_s(session, email=address, client=client, settings=settings)
    if retry_after is not None:
        audit.record(
            session,
            actor=_claimed(email),
            action="auth.login_blocked",
            entity_type="user",
            after={"client": client, "kind": kind, "retry_after_s": retry_after},
        )
        raise RateLimitedError(
            f"Too many failed logins; try again in {retry_after} seconds.",
            retry_after_s=retry_after,
            keep_writes=True,
        )
    user = get_by_email(session, address)
    if user is None:
        burn_verification(password)
        reason = "unknown email"
    elif not verify_password(user.password_hash, password):
        reason = "wrong password"
    elif not user.active:
        reason = "inactive user"
    else:
        return _start(
            session, user=user, password=password, client=client, kind=kind, settings=settings
        )
    session.add(LoginFailureRow(email=address, client=client))
    audit.record(
        session,
        actor=_claimed(email),
        action="auth.login_failed",
        entity_type="user",
        entity_id=None if user is None else user.id,
        after={"client": client, "kind": kind, "reason": reason},
    )
    raise AuthenticationError(BAD_CREDENTIALS, keep_writes=True)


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


def _locked_out(
    session: Session, *, user: UserRow, auth_token: AuthTokenRow, retry_after_s: int, why: str
) -> RateLimitedError:
    end_session(session, auth_token=auth_token, user=user, reason=why)
    return RateLimitedError(
        f"{why}: this session is ended, and logging in to this account is blocked for "
        f"{retry_after_s} seconds.",
        retry_after_s=retry_after_s,
        keep_writes=True,
    )


def signature_blocked(
    session: Session, *, user: UserRow, auth_token: AuthTokenRow, client: str, settings: Settings
) -> None:
    """Refuse (429, session ended) a signature while the signer's email or client is blocked."""
    retry_after = _blocked_for_s(session, email=user.email, client=client[:64], settings=settings)
    if retry_after is not None:
        raise _locked_out(
            session,
            user=user,
            auth_token=auth_token,
            retry_after_s=retry_after,
            why="Too many wrong passwords for this account",
        )


def signature_failed(
    session: Session, *, user: UserRow, auth_token: AuthTokenRow, client: str, settings: Settings
) -> int:
    """Count a wrong signature password as a failed login; at the limit end the session (429).

    Returns how many failures of the email count now (when below the limit).
    """
    client = client[:64]
    session.add(LoginFailureRow(email=user.email, client=client))
    session.flush()
    retry_after = _blocked_for_s(session, email=user.email, client=client, settings=settings)
    if retry_after is not None:
        raise _locked_out(
            session,
            user=user,
            auth_token=auth_token,
            retry_after_s=retry_after,
            why="Too many wrong passwords",
        )
    return _failures_since_login(session, email=user.email, settings=settings)


def _failures_since_login(session: Session, *, email: str, settings: Settings) -> int:
    since = utcnow() - timedelta(seconds=settings.login_window_s)
    last_success = session.scalar(
        select(func.max(AuthTokenRow.created_at)).join(UserRow).where(UserRow.email == email)
    )
    if last_success is not None:
        since = max(since, last_success)
    found = session.scalar(
        select(func.count())
        .select_from(LoginFailureRow)
        .where(LoginFailureRow.email == email, LoginFailureRow.at > since)
    )
    return int(found or 0)
