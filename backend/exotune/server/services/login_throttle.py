"""The failed-login throttle, and refused logins counted outside the audit chain.

The rules, and why they are so, are in the docstring of :mod:`.auth`. Here: a failure is a
``login_failures`` row; :func:`check` finds whether the (email, client) pair, the client or
the account (or, for a password sent through a session, that session) is blocked and for how
long; :func:`reserve` checks and takes an attempt's failure slot in one short transaction of
its own before the password is verified, and :func:`release` gives it back when the password
was right (review finding H2); :func:`count_refusal` records a refused attempt
(the block's first as an ``auth.login_blocked`` entry, the others as one more in the block's
``login_refusals`` row); :func:`report_refusals` carries a finished block's count into one
``auth.logins_refused`` entry.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Literal

from sqlalchemy import (
    ColumnElement,
    RowMapping,
    and_,
    delete,
    func,
    literal,
    or_,
    select,
    text,
    update,
)
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from ..db.base import UtcDateTime, utcnow
from ..db.engine import begin_write
from ..db.models import AuthTokenRow, LoginFailureRow, LoginRefusalRow, UserRow
from ..errors import InvalidInputError
from ..settings import Settings
from . import audit
from .users import normalize_email

Scope = Literal["pair", "client", "account"]
#: What blocks: a limit of login_refusals' scopes, or (only) the session's own failures.
BlockScope = Literal["pair", "client", "account", "session"]
#: Blocks of ended periods carried into the audit log by one login at most (the rest next time).
REPORT_BATCH = 50
#: A slot still pending after this long is ignored: its request died with its server process
#: (a SIGKILL, a crash) and never learnt whether the password was right. A client cannot leave
#: one (the server finishes the check of a request whose client went away). Counting it as a
#: failure would lock a clinician out after a few server crashes during signing
#: (tests/reliability/test_faults.py); ignoring it frees that slot once, after this long.
STALE_PENDING_S = 15
#: How long an attempt waits for others' pending slots to settle (past the stale age, so a dead
#: request's slot never refuses anyone), and how often it looks.
PENDING_WAIT_S, PENDING_POLL_S = STALE_PENDING_S + 1.0, 0.05


@dataclass(frozen=True)
class Block:
    """Logins of an (email, client) pair are refused for ``retry_after_s`` seconds.

    ``scope`` is the most specific limit that blocks (the pair, then the client, then the
    account; ``"session"`` when only the session's own failures do); ``own_pair`` is true
    when the pair's own failures block it, ``own_session`` when the failures made through
    the session the attempt came with reached ``login_max_failures`` (whatever addresses
    they came from: review finding M1).
    """

    retry_after_s: int
    scope: BlockScope
    own_pair: bool
    own_session: bool = False


@dataclass(frozen=True)
class Slot:
    """An attempt's failure, counted before its password is verified (:func:`reserve`)."""

    failure_id: int


def claimed(email: str) -> str:
    """An email as typed, for the audit trail only if it looks like one (not a pasted password)."""
    try:
        return normalize_email(email)
    except InvalidInputError:
        return "anonymous"


_ADVISORY_LOCK = text("SELECT pg_advisory_xact_lock(hashtextextended(:key, 0))")


def _lock(session: Session, *, email: str, client: str) -> None:
    """Serialize checking and taking failure slots of this email and of this client.

    SQLite: the database's write lock (writes are serialized anyway). PostgreSQL: two
    transaction-level advisory locks, the email's then the client's (always in this order:
    no deadlock), so attempts for other accounts and from other addresses do not wait.
    Held only until :func:`reserve` commits, never during the password's verification.
    """
    if begin_write(session):
        return
    for key in (f"exotune.login.email:{email}", f"exotune.login.client:{client}"):
        session.execute(_ADVISORY_LOCK, {"key": key})


def reserve(
    session: Session,
    *,
    email: str,
    client: str,
    settings: Settings,
    auth_token_id: int | None = None,
) -> Block | Slot:
    """Take an attempt's failure slot before its password is verified; or the Block refusing it.

    Checking and counting are one step under :func:`_lock`, committed before the slow
    verification: so concurrent attempts of one pair cannot all pass the check and then all
    be verified (review finding H2); at most ``login_max_failures`` of them are. A Block
    leaves the locks held by the caller's transaction (its refusal is written in it). The
    slot is a pending failure (of ``auth_token_id``'s session too) until :func:`release` (the
    password was right) or :func:`settle` (wrong). An attempt that is blocked only by others'
    pending slots waits (up to ``PENDING_WAIT_S``) until they are settled, without the locks:
    so concurrent right passwords all get in, one after another, as before.
    """
    limits: dict[str, Any] = {"email": email, "client": client, "settings": settings}
    deadline = time.monotonic() + PENDING_WAIT_S
    while True:
        _lock(session, email=email, client=client)
        block = check(session, auth_token_id=auth_token_id, **limits)
        if block is None:
            break
        if time.monotonic() >= deadline or (
            check(session, auth_token_id=auth_token_id, settled_only=True, **limits) is not None
        ):
            return block
        session.commit()  # nothing written: only the locks end
        time.sleep(PENDING_POLL_S)
    row = LoginFailureRow(email=email, client=client, auth_token_id=auth_token_id, pending=True)
    session.add(row)
    session.flush()
    session.commit()  # seen by every other attempt before this one's password is verified
    return Slot(failure_id=row.id)


def settle(session: Session, slot: Slot) -> None:
    """The password was wrong: its slot is a failure (with the caller's transaction)."""
    session.execute(
        update(LoginFailureRow)
        .where(LoginFailureRow.id == slot.failure_id)
        .values(pending=False)
        .execution_options(synchronize_session=False)
    )


def release(session: Session, slot: Slot) -> None:
    """The password was right: its slot is no failure (committed, whatever comes next)."""
    session.execute(delete(LoginFailureRow).where(LoginFailureRow.id == slot.failure_id))
    session.commit()


def _seconds_until(release: datetime, now: datetime) -> int | None:
    left_s = (release - now).total_seconds()
    return max(1, math.ceil(left_s)) if left_s > 0 else None


def _doublings(settings: Settings) -> int:
    """How many doublings of the base wait reach the window (the cap)."""
    ratio = settings.login_window_s / settings.login_lockout_base_s
    return max(0, math.ceil(math.log2(ratio))) if ratio > 1 else 0


def _settled() -> ColumnElement[bool]:
    """Failures whose password was found wrong (not slots still being verified)."""
    return LoginFailureRow.pending.is_(False)


def _counted(now: datetime) -> ColumnElement[bool]:
    """Failures and live pending slots: not the slots of requests that died (stale)."""
    stale = now - timedelta(seconds=STALE_PENDING_S)
    return or_(LoginFailureRow.pending.is_(False), LoginFailureRow.at > stale)


def _newest(session: Session, *where: ColumnElement[bool], limit: int) -> list[datetime]:
    query = select(LoginFailureRow.at).where(*where).order_by(LoginFailureRow.at.desc())
    return list(session.scalars(query.limit(limit)))


def _quiet_s(settings: Settings) -> int:
    """The quiet time that ends a run: twice the longest wait (one try per wait keeps it)."""
    return 2 * settings.login_window_s


def _run(newest_first: list[datetime], quiet_s: int) -> int:
    """How many of the newest failures form one run: none ``quiet_s`` after the one before."""
    run = 0
    for later, earlier in zip(newest_first, newest_first[1:], strict=False):
        run += 1
        if (later - earlier).total_seconds() > quiet_s:
            return run
    return len(newest_first)


def _growing_wait(
    newest_first: list[datetime], *, limit: int, settings: Settings, now: datetime
) -> int | None:
    """Seconds left of a run's wait: base at the limit, doubled by each further failure."""
    run = _run(newest_first, _quiet_s(settings))
    if run < limit:
        return None
    wait_s = min(settings.login_lockout_base_s * 2 ** (run - limit), settings.login_window_s)
    return _seconds_until(newest_first[0] + timedelta(seconds=wait_s), now)


def _pair_since(session: Session, *, email: str, client: str) -> datetime | None:
    """The pair's last successful login: its run of failures starts after it."""
    return session.scalar(
        select(func.max(AuthTokenRow.created_at))
        .join(UserRow)
        .where(UserRow.email == email, AuthTokenRow.client == client)
    )


def _pair_failures(
    session: Session,
    *,
    email: str,
    client: str,
    settings: Settings,
    extra: tuple[ColumnElement[bool], ...] = (),
) -> list[datetime]:
    where = [LoginFailureRow.email == email, LoginFailureRow.client == client, *extra]
    since = _pair_since(session, email=email, client=client)
    if since is not None:
        where.append(LoginFailureRow.at > since)
    limit = settings.login_max_failures + _doublings(settings) + 1
    return _newest(session, *where, limit=limit)


def pair_failures(session: Session, *, email: str, client: str, settings: Settings) -> int:
    """The length of the pair's current run of failures (the audit trail's count)."""
    newest = _pair_failures(session, email=email, client=client, settings=settings)
    return _run(newest, _quiet_s(settings))


def _session_spent(
    session: Session, *, auth_token_id: int, settings: Settings, extra: tuple[Any, ...]
) -> bool:
    """Whether the failures made through this session reached ``login_max_failures``."""
    made = session.scalar(
        select(func.count())
        .select_from(LoginFailureRow)
        .where(LoginFailureRow.auth_token_id == auth_token_id, *extra)
    )
    return int(made or 0) >= settings.login_max_failures


def _client_wait(
    session: Session, *, client: str, settings: Settings, now: datetime, extra: tuple[Any, ...]
) -> int | None:
    """The client's limit is a plain window: refused until fewer than the limit remain in it."""
    client_limit = settings.login_max_failures_per_client
    by_client = _newest(
        session,
        LoginFailureRow.client == client,
        LoginFailureRow.at > now - timedelta(seconds=settings.login_window_s),
        *extra,
        limit=client_limit,
    )
    if len(by_client) < client_limit:
        return None
    return _seconds_until(by_client[-1] + timedelta(seconds=settings.login_window_s), now)


def check(
    session: Session,
    *,
    email: str,
    client: str,
    settings: Settings,
    auth_token_id: int | None = None,
    settled_only: bool = False,
) -> Block | None:
    """Whether logins of this email from this client are refused now, and for how long.

    With ``auth_token_id`` (a password sent through a session), also whether that session's
    own failures reached the limit. ``settled_only``: not counting slots still pending.
    """
    now = utcnow()
    extra = (_settled(),) if settled_only else (_counted(now),)
    pair = _growing_wait(
        _pair_failures(session, email=email, client=client, settings=settings, extra=extra),
        limit=settings.login_max_failures,
        settings=settings,
        now=now,
    )
    account_limit = settings.login_max_failures_per_account
    account = _growing_wait(
        _newest(
            session,
            LoginFailureRow.email == email,
            *extra,
            limit=account_limit + _doublings(settings) + 1,
        ),
        limit=account_limit,
        settings=settings,
        now=now,
    )
    client_wait = _client_wait(session, client=client, settings=settings, now=now, extra=extra)
    spent = auth_token_id is not None and _session_spent(
        session, auth_token_id=auth_token_id, settings=settings, extra=extra
    )
    waits: dict[Scope, int | None] = {"pair": pair, "client": client_wait, "account": account}
    blocking = [(scope, wait) for scope, wait in waits.items() if wait is not None]
    if not blocking and not spent:
        return None
    return Block(
        # A spent session is ended: log in again, as soon as no other limit blocks.
        retry_after_s=max((wait for _, wait in blocking), default=1),
        scope=blocking[0][0] if blocking else "session",
        own_pair=pair is not None,
        own_session=spent,
    )


def _key(scope: Scope, email: str, client: str) -> list[ColumnElement[bool]]:
    """The open refusal row of a block: per pair, per client (any email), per account."""
    return [
        LoginRefusalRow.scope == scope,
        LoginRefusalRow.email == ("" if scope == "client" else email),
        LoginRefusalRow.client == ("" if scope == "account" else client),
        LoginRefusalRow.reported_at.is_(None),
    ]


def _add_one(
    session: Session, key: list[ColumnElement[bool]], now: datetime, until: datetime
) -> bool:
    """One more refusal in the open block of ``key``; False when there is none."""
    result = session.execute(
        update(LoginRefusalRow)
        .where(*key)
        .values(
            refused=LoginRefusalRow.refused + 1,
            first_at=func.coalesce(LoginRefusalRow.first_at, literal(now, UtcDateTime())),
            last_at=now,
            until=until,
        )
        .execution_options(synchronize_session=False)
    )
    return bool(result.rowcount == 1)  # type: ignore[attr-defined]


def _open(
    session: Session, *, scope: Scope, email: str, client: str, now: datetime, until: datetime
) -> LoginRefusalRow | None:
    """A new block's row; None when another request opened that block at the same moment."""
    row = LoginRefusalRow(
        scope=scope,
        email="" if scope == "client" else email,
        client="" if scope == "account" else client,
        started_at=now,
        until=until,
        refused=0,
    )
    try:
        with session.begin_nested():  # the unique index allows one open row per block
            session.add(row)
            session.flush()
    except IntegrityError:
        return None
    return row


def count_refusal(
    session: Session, *, block: Block, email: str, client: str, actor: str, kind: str
) -> None:
    """Record a refused login: a block's first is audited, the further ones are counted.

    Also a refused signature or password change (``kind``) whose session stays open.
    """
    if block.scope == "session":
        raise ValueError("a spent session is ended, not counted as a refusal")
    now = utcnow()
    until = now + timedelta(seconds=block.retry_after_s)
    key = _key(block.scope, email, client)
    _report(session, and_(*key, LoginRefusalRow.until <= now), now=now)  # an earlier block
    for _ in range(3):  # another request may open or report the block in between
        if _add_one(session, key, now, until):
            return
        row = _open(session, scope=block.scope, email=email, client=client, now=now, until=until)
        if row is not None:
            break
    else:
        row = None  # never seen: then this refusal is audited on its own, never lost
    entry = audit.record(
        session,
        actor=actor,
        action="auth.login_blocked",
        entity_type="user",
        after={
            "client": client,
            "kind": kind,
            "retry_after_s": block.retry_after_s,
            "scope": block.scope,
        },
    )
    if row is not None:
        row.blocked_entry_id = entry.id
        session.flush()


def report_refusals(session: Session, *, email: str, client: str) -> None:
    """Carry the counts of blocks that are over (this attempt's, or any ended) into the log.

    Called when a login of this pair is checked (none of its scopes blocks it any more).
    """
    now = utcnow()
    mine = [and_(*_key(scope, email, client)) for scope in ("pair", "client", "account")]
    _report(session, or_(LoginRefusalRow.until <= now, *mine), now=now)


def _report(session: Session, which: ColumnElement[bool], *, now: datetime) -> None:
    """Mark these open blocks reported, each with further refusals as one audit entry."""
    ids = (
        select(LoginRefusalRow.id)
        .where(LoginRefusalRow.reported_at.is_(None), which)
        .order_by(LoginRefusalRow.id)
        .limit(REPORT_BATCH)
    )
    reported = session.execute(
        update(LoginRefusalRow)
        .where(LoginRefusalRow.id.in_(ids.scalar_subquery()), LoginRefusalRow.reported_at.is_(None))
        .values(reported_at=now)
        .returning(*_REPORTED)
        .execution_options(synchronize_session=False)
    ).mappings()
    for row in sorted(reported, key=lambda r: int(r["id"])):
        if row["refused"]:
            _audit_count(session, row)


_REPORTED = (
    LoginRefusalRow.id,
    LoginRefusalRow.scope,
    LoginRefusalRow.email,
    LoginRefusalRow.client,
    LoginRefusalRow.refused,
    LoginRefusalRow.first_at,
    LoginRefusalRow.last_at,
    LoginRefusalRow.blocked_entry_id,
)


def _audit_count(session: Session, row: RowMapping) -> None:
    first, last = row["first_at"], row["last_at"]
    after: dict[str, Any] = {
        "scope": row["scope"],
        "client": row["client"] or None,
        "refused": row["refused"],
        "first": None if first is None else audit.format_time(first),
        "last": None if last is None else audit.format_time(last),
        "blocked_entry_id": row["blocked_entry_id"],
    }
    audit.record(
        session,
        actor=claimed(row["email"]) if row["email"] else "anonymous",
        action="auth.logins_refused",
        entity_type="user",
        after=after,
    )
