"""Append-only, hash-chained audit log: record entries, list and filter them, verify the chain.

Each entry stores ``prev_hash`` (the hash of the entry before it; 64 zeros for the
first) and ``hash = sha256(prev_hash + canonical JSON of the entry)``. The canonical
JSON has sorted keys, no whitespace, UTF-8 text and UTC times as
``YYYY-MM-DDTHH:MM:SS.ffffffZ``; the entry is ``at, actor, action, entity_type,
entity_id, before, after`` (the row id is not hashed: it is assigned by the database;
the order of the chain is the order of ids).

Concurrency: the previous hash is read inside the writing transaction, after taking
the chain lock, so two transactions can never chain onto the same entry.

* PostgreSQL: ``pg_advisory_xact_lock`` on one fixed key. Unlike ``SELECT … FOR
  UPDATE`` on the newest row it also serializes the very first entry (an empty
  table has no row to lock), and it is released by commit or rollback.
* SQLite: a no-op ``UPDATE`` takes the database write lock (SQLite has one writer
  at a time), and the lock is held until commit; the read after it sees the newest entry.

The lock is held until the request's transaction ends, so services record the audit
entry as their last step.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import Select, func, select, text
from sqlalchemy.orm import Session

from ..db.base import utcnow
from ..db.models import AuditEventRow, DeviceRow, UserRow

GENESIS_HASH = "0" * 64
_POSTGRES_LOCK_KEY = 0x6578_6F74_756E_6501  # b"exotune" + 1: the audit chain's advisory lock

# Keys that would carry secrets; record() refuses them anywhere in before/after.
SECRET_KEYS = frozenset(
    {
        "password",
        "password_hash",
        "token",
        "token_hash",
        "access_token",
        "csrf_token",
        "csrf_token_hash",
    }
)


def actor_of(*, user: UserRow | None = None, device: DeviceRow | None = None) -> str:
    """The actor name of an audit entry: a user's email, ``device:<serial>`` or ``system``."""
    if user is not None:
        return user.email
    if device is not None:
        return f"device:{device.serial}"
    return "system"


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no whitespace: the form that is hashed."""
    return json.dumps(
        value, sort_keys=True, separators=(",", ":"), ensure_ascii=False, allow_nan=False
    )


def format_time(at: datetime) -> str:
    """A UTC time as hashed: ``2026-01-31T12:00:00.000000Z``."""
    return at.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def entry_hash(
    prev_hash: str,
    *,
    at: datetime,
    actor: str,
    action: str,
    entity_type: str,
    entity_id: str | None,
    before: Mapping[str, Any] | None,
    after: Mapping[str, Any] | None,
) -> str:
    """The hash of one entry chained onto ``prev_hash``."""
    entry = {
        "at": format_time(at),
        "actor": actor,
        "action": action,
        "entity_type": entity_type,
        "entity_id": entity_id,
        "before": before,
        "after": after,
    }
    return hashlib.sha256((prev_hash + canonical_json(entry)).encode("utf-8")).hexdigest()


def _refuse_secrets(value: Any, where: str) -> None:
    if isinstance(value, Mapping):
        for key, item in value.items():
            if str(key).lower() in SECRET_KEYS:
                raise ValueError(f"audit {where} must not contain {key!r}")
            _refuse_secrets(item, where)
    elif isinstance(value, list | tuple):
        for item in value:
            _refuse_secrets(item, where)


def _lock_chain(session: Session) -> None:
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        session.execute(select(func.pg_advisory_xact_lock(_POSTGRES_LOCK_KEY)))
    elif dialect == "sqlite":
        session.execute(text("UPDATE audit_events SET hash = hash WHERE 1 = 0"))


def record(
    session: Session,
    *,
    actor: str,
    action: str,
    entity_type: str,
    entity_id: str | int | None = None,
    before: Mapping[str, Any] | None = None,
    after: Mapping[str, Any] | None = None,
) -> AuditEventRow:
    """Append one entry to the audit chain (in the caller's transaction)."""
    _refuse_secrets(before, "before")
    _refuse_secrets(after, "after")
    before_json = json.loads(canonical_json(before)) if before is not None else None
    after_json = json.loads(canonical_json(after)) if after is not None else None
    session.flush()  # the audited change goes first; then the chain lock is taken last
    _lock_chain(session)
    prev_hash = session.scalar(
        select(AuditEventRow.hash).order_by(AuditEventRow.id.desc()).limit(1)
    )
    prev_hash = prev_hash or GENESIS_HASH
    at = utcnow()
    key = None if entity_id is None else str(entity_id)
    event = AuditEventRow(
        at=at,
        actor=actor,
        action=action,
        entity_type=entity_type,
        entity_id=key,
        before=before_json,
        after=after_json,
        prev_hash=prev_hash,
        hash=entry_hash(
            prev_hash,
            at=at,
            actor=actor,
            action=action,
            entity_type=entity_type,
            entity_id=key,
            before=before_json,
            after=after_json,
        ),
    )
    session.add(event)
    session.flush()
    return event


#: Routine sign-in entries: the page hides them by default (``include_logins=False``) so
#: that approvals and rejections are not drowned. Failed and blocked logins are not routine.
LOGIN_ACTIONS = frozenset({"auth.login", "auth.logout", "auth.session_ended"})


@dataclass(frozen=True)
class AuditFilter:
    """Which entries a list or an export holds; ``since`` inclusive, ``until`` exclusive."""

    entity_type: str | None = None
    entity_id: str | None = None
    action: str | None = None
    since: datetime | None = None
    until: datetime | None = None
    include_logins: bool = True


def _filtered(query: Select[AuditEventRow], where: AuditFilter) -> Select[AuditEventRow]:
    if where.entity_type is not None:
        query = query.where(AuditEventRow.entity_type == where.entity_type)
    if where.entity_id is not None:
        query = query.where(AuditEventRow.entity_id == where.entity_id)
    if where.action is not None:
        query = query.where(AuditEventRow.action == where.action)
    if where.since is not None:
        query = query.where(AuditEventRow.at >= where.since)
    if where.until is not None:
        query = query.where(AuditEventRow.at < where.until)
    if not where.include_logins:
        query = query.where(AuditEventRow.action.not_in(sorted(LOGIN_ACTIONS)))
    return query


def list_events(
    session: Session,
    *,
    entity_type: str | None = None,
    entity_id: str | None = None,
    action: str | None = None,
    where: AuditFilter | None = None,
    limit: int = 100,
    offset: int = 0,
) -> list[AuditEventRow]:
    """List audit entries, newest first (``where``, or the three keyword filters)."""
    where = where or AuditFilter(entity_type=entity_type, entity_id=entity_id, action=action)
    query = select(AuditEventRow).order_by(AuditEventRow.id.desc()).limit(limit).offset(offset)
    return list(session.scalars(_filtered(query, where)))


def iter_events(
    session: Session, *, where: AuditFilter, batch: int = 500
) -> Iterator[AuditEventRow]:
    """Yield the matching entries oldest first (chain order), ``batch`` rows at a time."""
    query = _filtered(select(AuditEventRow).order_by(AuditEventRow.id), where)
    yield from session.scalars(query.execution_options(yield_per=batch))


def action_counts(session: Session, *, limit: int, offset: int = 0) -> list[tuple[str, int]]:
    """The actions the log holds, with their number of entries, by name (a page of them)."""
    query = (
        select(AuditEventRow.action, func.count())
        .group_by(AuditEventRow.action)
        .order_by(AuditEventRow.action)
        .limit(limit)
        .offset(offset)
    )
    return [(action, count) for action, count in session.execute(query)]


@dataclass(frozen=True)
class ChainReport:
    """Result of walking the chain: how many entries are intact, and the first broken one."""

    entries: int
    head_hash: str
    broken_id: int | None = None
    reason: str | None = None

    @property
    def ok(self) -> bool:
        """True when every entry matches its hash and links to the one before it."""
        return self.broken_id is None


def verify_chain(session: Session) -> ChainReport:
    """Walk the audit chain in id order and report the first entry that does not match."""
    prev_hash, count = GENESIS_HASH, 0
    rows = session.scalars(
        select(AuditEventRow).order_by(AuditEventRow.id).execution_options(yield_per=500)
    )
    for event in rows:
        if event.prev_hash != prev_hash:
            return ChainReport(
                count,
                prev_hash,
                event.id,
                "its prev_hash is not the hash of the entry before it "
                "(an entry was removed, reordered or rewritten)",
            )
        expected = entry_hash(
            prev_hash,
            at=event.at,
            actor=event.actor,
            action=event.action,
            entity_type=event.entity_type,
            entity_id=event.entity_id,
            before=event.before,
            after=event.after,
        )
        if expected != event.hash:
            return ChainReport(
                count, prev_hash, event.id, "its content does not match its hash (it was edited)"
            )
        prev_hash, count = event.hash, count + 1
    return ChainReport(count, prev_hash)


def describe(report: ChainReport) -> str:
    """A sentence for a chain report (what ``exotune audit verify`` prints)."""
    if report.ok:
        return f"chain intact: {report.entries} entries"
    return (
        f"audit chain broken at entry {report.broken_id}: {report.reason}; "
        f"the {report.entries} entries before it are intact"
    )
