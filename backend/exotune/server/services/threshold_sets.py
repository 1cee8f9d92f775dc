"""Threshold sets of a subject: versions, views, manual proposals (decisions: approvals.py).

Versions count per subject (1, 2, …); the subject's *current version* is the highest one
("0" with none) and is what ``If-Match`` must name when approving. An approved set is
immutable: approval supersedes the previously approved set in the same transaction, and
no service changes an approved set's document.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ...core.types import ThresholdSet, Transition
from ..db.engine import begin_write
from ..db.models import PersonalizationStepRow, SubjectRow, ThresholdSetRow, UserRow
from ..errors import InvalidInputError
from . import audit, set_verdicts
from .common import get_or_404
from .subjects import get_subject

APPROVAL_MEANING = "approved for use"


def snapshot(row: ThresholdSetRow) -> dict[str, Any]:
    """What the audit log records of a threshold set."""
    return {
        "subject_id": row.subject_id,
        "version": row.version,
        "status": row.status,
        "source_method": row.source_method,
        "tuning_job_id": row.tuning_job_id,
        "thresholds": row.document.get("thresholds"),
        "decision_meaning": row.decision_meaning,
    }


def current_version(session: Session, *, subject_id: int) -> int:
    """The subject's highest threshold-set version (0 with none)."""
    found = session.scalar(
        select(func.max(ThresholdSetRow.version)).where(ThresholdSetRow.subject_id == subject_id)
    )
    return int(found or 0)


def approved_set(session: Session, *, subject_id: int) -> ThresholdSetRow | None:
    """The subject's approved threshold set, if any (what the device channel serves)."""
    return session.scalar(
        select(ThresholdSetRow).where(
            ThresholdSetRow.subject_id == subject_id, ThresholdSetRow.status == "approved"
        )
    )


def approved_set_at(
    session: Session, *, subject_id: int, moment: datetime
) -> ThresholdSetRow | None:
    """The set that was the subject's approved one at ``moment`` (it may be superseded now).

    An approval supersedes the set before it and keeps its own ``decided_at``, so the set in
    force at ``moment`` is the newest approval decided by then.
    """
    return session.scalar(
        select(ThresholdSetRow)
        .where(
            ThresholdSetRow.subject_id == subject_id,
            ThresholdSetRow.status.in_(("approved", "superseded")),
            ThresholdSetRow.decided_at <= moment,
        )
        .order_by(ThresholdSetRow.decided_at.desc(), ThresholdSetRow.version.desc())
        .limit(1)
    )


def base_thresholds(session: Session, *, subject: SubjectRow) -> ThresholdSet:
    """The subject's approved thresholds, else the Table I defaults of its exoskeleton."""
    row = approved_set(session, subject_id=subject.id)
    if row is not None:
        return ThresholdSet.from_dict(row.document)
    try:
        return ThresholdSet.default(subject.exo_model)
    except ValueError:
        raise InvalidInputError(
            f"Subject {subject.code} wears a {subject.exo_model!r} exoskeleton, which has no "
            "Table I defaults: send a full threshold document (with exo_model)."
        ) from None


def list_sets(
    session: Session, *, subject_id: int, limit: int | None = None, offset: int = 0
) -> list[ThresholdSetRow]:
    """The subject's threshold sets, newest version first."""
    get_subject(session, subject_id=subject_id)
    return list(
        session.scalars(
            select(ThresholdSetRow)
            .where(ThresholdSetRow.subject_id == subject_id)
            .order_by(ThresholdSetRow.version.desc())
            .limit(limit)
            .offset(offset)
        )
    )


def emails_of(session: Session, user_ids: Iterable[int | None]) -> dict[int, str]:
    """User id → email for these ids, in one query (ids of deleted users are absent)."""
    ids = {i for i in user_ids if i is not None}
    if not ids:
        return {}
    return {
        int(uid): str(email)
        for uid, email in session.execute(
            select(UserRow.id, UserRow.email).where(UserRow.id.in_(ids))
        )
    }


def _fields(
    row: ThresholdSetRow, emails: dict[int, str], runs: dict[int, dict[str, int]]
) -> dict[str, Any]:
    """The fields of ``ThresholdSetOut`` (its validation aliases: document, decision_meaning)."""
    return {
        "id": row.id,
        "subject_id": row.subject_id,
        "version": row.version,
        "status": row.status,
        "source_method": row.source_method,
        "tuning_job_id": row.tuning_job_id,
        "document": row.document,
        "metrics": row.metrics,
        "created_by": row.created_by,
        "created_by_email": emails.get(row.created_by) if row.created_by is not None else None,
        "created_at": row.created_at,
        "decided_by": row.decided_by,
        "decided_by_email": emails.get(row.decided_by) if row.decided_by is not None else None,
        "decided_at": row.decided_at,
        "decision_meaning": row.decision_meaning,
        "personalization": runs.get(row.id),
    }


def _runs_of(session: Session, set_ids: list[int]) -> dict[int, dict[str, int]]:
    """Set id → ``{run_id, step}`` of the personalization step that proposed it."""
    if not set_ids:
        return {}
    rows = session.execute(
        select(
            PersonalizationStepRow.threshold_set_id,
            PersonalizationStepRow.run_id,
            PersonalizationStepRow.number,
        ).where(PersonalizationStepRow.threshold_set_id.in_(set_ids))
    ).all()
    return {int(s): {"run_id": run_id, "step": n} for s, run_id, n in rows if s is not None}


def set_views(session: Session, rows: Sequence[ThresholdSetRow]) -> list[dict[str, Any]]:
    """Threshold sets as the API shows them, with who proposed and decided them (one query)."""
    emails = emails_of(session, [i for row in rows for i in (row.created_by, row.decided_by)])
    runs = _runs_of(session, [row.id for row in rows])
    return [_fields(row, emails, runs) for row in rows]


def set_view(session: Session, row: ThresholdSetRow) -> dict[str, Any]:
    """One threshold set as the API shows it."""
    return set_views(session, [row])[0]


def _in_omega(thresholds: ThresholdSet) -> ThresholdSet:
    """The set, if every device-facing value lies in the safe envelope (Ω, band, detector)."""
    problems = thresholds.out_of_bounds()
    if problems:
        raise InvalidInputError(
            "Thresholds outside the search space Ω: " + "; ".join(problems) + "."
        )
    outside = thresholds.envelope_problems()
    if outside:
        raise InvalidInputError(
            "Settings outside the safe envelope (docs/architecture.md §2.10): "
            + "; ".join(outside)
            + "."
        )
    return thresholds


def parse_document(
    session: Session, *, subject: SubjectRow, document: dict[str, Any]
) -> ThresholdSet:
    """A full threshold document, or ``{thresholds: {…}}`` over the subject's current set."""
    if "exo_model" in document:
        try:
            thresholds = ThresholdSet.from_dict(document)
        except ValueError as exc:
            raise InvalidInputError(f"Not a valid threshold document: {exc}.") from None
        if thresholds.exo_model != subject.exo_model:
            raise InvalidInputError(
                f"The document is for a {thresholds.exo_model!r} exoskeleton but subject "
                f"{subject.code} wears a {subject.exo_model!r} one."
            )
        return _in_omega(thresholds)
    extra = [name for name in ("thr_band_deg", "detector") if document.get(name) is not None]
    if extra:  # they were dropped without a word before (issue 17 #5)
        raise InvalidInputError(
            f"{' and '.join(extra)} belong to a full threshold document: send it with exo_model "
            "(and every field), or send only thresholds to change them over the current set."
        )
    raw = document.get("thresholds") or {}
    updates: dict[Transition, float] = {}
    for name, value in raw.items():
        try:
            updates[Transition(name)] = float(value)
        except ValueError:
            names = ", ".join(t.value for t in Transition)
            raise InvalidInputError(f"Unknown transition {name!r}; use one of {names}.") from None
    if not updates:
        raise InvalidInputError("Send at least one threshold, e.g. {'thresholds': {'W-S': 20}}.")
    return _in_omega(base_thresholds(session, subject=subject).with_values(updates))


def lock_subject(session: Session, subject_id: int) -> None:
    """Take the write lock under which a subject's sets change (approvals.py's docstring).

    SQLite: ``BEGIN IMMEDIATE`` (the whole database); PostgreSQL: the subject's row.
    """
    if not begin_write(session):
        session.execute(select(SubjectRow.id).where(SubjectRow.id == subject_id).with_for_update())


def add_proposed(
    session: Session,
    *,
    subject: SubjectRow,
    thresholds: ThresholdSet,
    source_method: str,
    actor: str,
    created_by: int | None = None,
    tuning_job_id: int | None = None,
    metrics: dict[str, Any] | None = None,
) -> ThresholdSetRow:
    """Store a proposed set as the subject's next version and audit it."""
    lock_subject(session, subject.id)  # two proposals at once would take one version number
    row = ThresholdSetRow(
        subject_id=subject.id,
        version=current_version(session, subject_id=subject.id) + 1,
        status="proposed",
        document=thresholds.to_dict(),
        source_method=source_method,
        tuning_job_id=tuning_job_id,
        metrics=metrics or {},
        created_by=created_by,
    )
    session.add(row)
    session.flush()
    audit.record(
        session,
        actor=actor,
        action="threshold_set.proposed",
        entity_type="threshold_set",
        entity_id=row.id,
        after=snapshot(row),
    )
    return row


def propose_manual(
    session: Session, *, subject_id: int, document: dict[str, Any], user: UserRow
) -> ThresholdSetRow:
    """Propose a manual threshold set (validated against Ω), judged on the subject's trials."""
    subject = get_subject(session, subject_id=subject_id)
    thresholds = parse_document(session, subject=subject, document=document)
    metrics = set_verdicts.judge_set(
        session,
        subject=subject,
        thresholds=thresholds,
        base_row=approved_set(session, subject_id=subject.id),
        at="proposal",
    )
    return add_proposed(
        session,
        subject=subject,
        thresholds=thresholds,
        source_method="manual",
        actor=audit.actor_of(user=user),
        created_by=user.id,
        metrics=metrics,
    )


def get_set(session: Session, *, set_id: int) -> ThresholdSetRow:
    """The threshold set with this id, or 404."""
    return get_or_404(session, ThresholdSetRow, set_id, "threshold set")
