"""What the API shows of exploration grants: a grant with its trial's chunks; a session's list.

Read-only (services/exploration.py decides, services/exploration_end.py ends). A grant whose
time limit passed before its end was stored is shown as ``expired`` with the reason.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from ...device import document as documents
from ..db.base import utcnow
from ..db.models import (
    ExplorationGrantRow,
    SampleChunkRow,
    ThresholdSetRow,
    UserRow,
    VisitSessionRow,
)
from ..errors import NotFoundError
from .exploration_end import not_after_of, unbound_reason, unbound_too_long
from .signing import SigningKey


def _chunk_counts(session: Session, found: ExplorationGrantRow) -> dict[str, int]:
    """The trial's chunks by what the device reported in force (exploration, approved, none)."""
    if found.trial_id is None:
        return {"exploration": 0, "other": 0, "unreported": 0}
    counts: Counter[str] = Counter()
    for in_force in session.scalars(
        select(SampleChunkRow.thresholds_in_force).where(SampleChunkRow.trial_id == found.trial_id)
    ):
        if not isinstance(in_force, dict):
            counts["unreported"] += 1
        elif in_force.get("single_trial") and in_force.get("threshold_set_id") == (
            found.threshold_set_id
        ):
            counts["exploration"] += 1
        else:
            counts["other"] += 1
    return {k: counts[k] for k in ("exploration", "other", "unreported")}


def grant_view(
    session: Session, found: ExplorationGrantRow, *, key: SigningKey | None = None
) -> dict[str, Any]:
    """What the API shows of a grant (in force or pending past its limit: shown as expired)."""
    signer = session.get(UserRow, found.granted_by) if found.granted_by else None
    explored = session.get_one(ThresholdSetRow, found.threshold_set_id)
    limit = not_after_of(found)
    document_hash = None
    if key is not None and found.document is not None:
        document_hash = documents.document_hash(key.sign(found.document))
    status, end_reason = found.status, found.end_reason
    if status == "in_force" and limit is not None and utcnow() >= limit:
        status, end_reason = "expired", f"max_duration_s ({found.max_duration_s} s) passed"
    elif unbound_too_long(found):  # stored so at the session's next trial start or grant
        status, end_reason = "expired", unbound_reason(found)
    return {
        "id": found.id,
        "threshold_set_id": found.threshold_set_id,
        "threshold_set_version": explored.version,
        "session_id": found.session_id,
        "trial_id": found.trial_id,
        "status": status,
        "max_duration_s": found.max_duration_s,
        "granted_by_email": signer.email if signer else None,
        "granted_at": found.granted_at,
        "started_at": found.started_at,
        "not_after": limit,
        "ended_at": found.ended_at,
        "end_reason": end_reason,
        "document_hash": document_hash,
        "chunks": _chunk_counts(session, found),
    }


def grants_of_session(
    session: Session, *, session_id: int, limit: int = 100, offset: int = 0
) -> list[ExplorationGrantRow]:
    """A page of a session's grants, newest first (404 for an unknown session)."""
    if session.get(VisitSessionRow, session_id) is None:
        raise NotFoundError(f"There is no session with id {session_id}.")
    return list(
        session.scalars(
            select(ExplorationGrantRow)
            .where(ExplorationGrantRow.session_id == session_id)
            .order_by(ExplorationGrantRow.id.desc())
            .limit(limit)
            .offset(offset)
        )
    )
