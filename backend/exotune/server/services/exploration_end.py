"""How an exploration grant ends: the one writer of its end, with an audited reason.

A pending or in-force grant ends at its trial's stop, a clinician's revoke, its time limits,
another trial's start and the session's end (services/exploration.py), and — decided here —
when a decision on the subject's sets takes away what its signer saw (issue 19, review
findings 2 and 4): the rejection of its set (``revoked``, by the rejecting clinician:
:data:`SET_REJECTED`) and the approval of any set of its subject (``expired``:
:data:`APPROVED_CHANGED`), since its single-trial document runs beside the approved set.
Its time limits are here too (``not_after``, ``bind_before``). Imports no other service but
the audit, so approvals.py ends grants without a cycle.

Concurrency: these run under the subject's write lock (the decision's) and lock the grants
``FOR UPDATE``; a trial start binding the grant locks it too, so one of the two waits. On
PostgreSQL a grant bound meanwhile is seen ``in_force`` once the start commits (the row is
read again after the lock) and is ended all the same; on SQLite one writer runs at a time.
"""

from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from ..db.base import utcnow
from ..db.models import ExplorationGrantRow, ThresholdSetRow
from . import audit

LIVE = ("pending", "in_force")
#: Why a grant ends when its set is rejected (``revoked``, by the rejecting clinician).
SET_REJECTED = "threshold set rejected"
#: Why a grant ends when a set of its subject is approved (``expired``).
APPROVED_CHANGED = "the approved set changed"
TURNED_OFF = "exploration trials are off on this server"


def not_after_of(found: ExplorationGrantRow) -> datetime | None:
    """When the grant's document stops being valid (None before it is bound)."""
    if found.started_at is None:
        return None
    return found.started_at + timedelta(seconds=found.max_duration_s)


def unbound_too_long(found: ExplorationGrantRow) -> bool:
    """A pending grant whose trial did not start by ``bind_before``: it never binds."""
    return found.status == "pending" and utcnow() >= found.bind_before


def unbound_reason(found: ExplorationGrantRow) -> str:
    """Why a pending grant expired unbound."""
    ttl_s = round((found.bind_before - found.granted_at).total_seconds())
    return f"no trial started within {ttl_s} s of the grant (EXOTUNE_EXPLORATION_PENDING_TTL_S)"


def end(
    session: Session, found: ExplorationGrantRow, *, status: str, reason: str, actor: str
) -> bool:
    """End a pending or in-force grant (conditional: True only for the request that ended it)."""
    before = found.status
    if before not in LIVE:
        return False
    result = session.execute(
        update(ExplorationGrantRow)
        .where(ExplorationGrantRow.id == found.id, ExplorationGrantRow.status == before)
        .values(status=status, ended_at=utcnow(), end_reason=reason)
        .execution_options(synchronize_session=False)
    )
    if result.rowcount != 1:  # type: ignore[attr-defined]
        return False
    session.refresh(found)
    audit.record(
        session,
        actor=actor,
        action=f"exploration.{status}",
        entity_type="exploration_grant",
        entity_id=found.id,
        before={"status": before},
        after={"status": status, "trial_id": found.trial_id, "reason": reason},
    )
    return True


def _end_live(
    session: Session, *, where: Sequence[Any], status: str, reason: str, actor: str
) -> list[ExplorationGrantRow]:
    """End every pending or in-force grant matching ``where``; the ones this call ended."""
    found = session.scalars(
        select(ExplorationGrantRow)
        .where(ExplorationGrantRow.status.in_(LIVE), *where)
        .order_by(ExplorationGrantRow.id)
        .with_for_update()
        .execution_options(populate_existing=True)
    ).all()
    return [g for g in found if end(session, g, status=status, reason=reason, actor=actor)]


def on_set_rejected(session: Session, *, set_id: int, actor: str) -> list[ExplorationGrantRow]:
    """A rejected set runs on no device: its pending or in-force grants are revoked."""
    return _end_live(
        session,
        where=[ExplorationGrantRow.threshold_set_id == set_id],
        status="revoked",
        reason=SET_REJECTED,
        actor=actor,
    )


def on_approved_set_changed(
    session: Session, *, subject_id: int, actor: str
) -> list[ExplorationGrantRow]:
    """The subject's approved set changed: grants signed beside the old one expire."""
    of_subject = select(ThresholdSetRow.id).where(ThresholdSetRow.subject_id == subject_id)
    return _end_live(
        session,
        where=[ExplorationGrantRow.threshold_set_id.in_(of_subject)],
        status="expired",
        reason=APPROVED_CHANGED,
        actor=actor,
    )


def on_turned_off(session: Session) -> list[ExplorationGrantRow]:
    """At the start of a server with exploration trials off: no grant made while they were on
    binds or is served any more (each ends ``expired``, audited with actor ``system``)."""
    return _end_live(session, where=[], status="expired", reason=TURNED_OFF, actor="system")
