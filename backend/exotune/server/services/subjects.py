"""Subjects: pseudonymous codes (unique), exoskeleton model, optional body data."""

from __future__ import annotations

from typing import Any

from sqlalchemy import distinct, func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from ..db.base import utcnow
from ..db.models import (
    LabelRow,
    SampleChunkRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
    VisitSessionRow,
)
from ..errors import ConflictError, NotFoundError
from ..schemas.subjects import SubjectCreate, SubjectUpdate
from . import audit
from .codes import shown
from .common import get_or_404
from .subject_accuracy import device_accuracy

FIELDS = ("code", "exo_model", "height_cm", "weight_kg", "notes")


def snapshot(subject: SubjectRow) -> dict[str, Any]:
    """What the audit log records of a subject."""
    return {name: getattr(subject, name) for name in FIELDS}


def _duplicate(code: str) -> ConflictError:
    return ConflictError(f"A subject with the code {code!r} already exists.")


def _code_taken(session: Session, code: str, *, other_than: int | None = None) -> bool:
    query = select(SubjectRow.id).where(SubjectRow.code == code)
    if other_than is not None:
        query = query.where(SubjectRow.id != other_than)
    return session.scalar(query) is not None


def create_subject(session: Session, *, subject_in: SubjectCreate, actor: str) -> SubjectRow:
    """Create a subject with a new, unique code."""
    if _code_taken(session, subject_in.code):
        raise _duplicate(subject_in.code)
    subject = SubjectRow(**subject_in.model_dump())
    session.add(subject)
    try:
        session.flush()
    except IntegrityError:  # a concurrent request took the code first
        raise _duplicate(subject_in.code) from None
    audit.record(
        session,
        actor=actor,
        action="subject.created",
        entity_type="subject",
        entity_id=subject.id,
        after=snapshot(subject),
    )
    return subject


def get_subject(session: Session, *, subject_id: int) -> SubjectRow:
    """The subject with this id, or 404."""
    return get_or_404(session, SubjectRow, subject_id, "subject")


def get_subject_by_code(session: Session, *, code: str) -> SubjectRow:
    """The subject with this code, or 404."""
    subject = session.scalar(select(SubjectRow).where(SubjectRow.code == code))
    if subject is None:
        raise NotFoundError(f"There is no subject with the code {shown(code)}.")
    return subject


def _escape_like(text: str) -> str:
    return text.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")


def list_subjects(
    session: Session, *, q: str | None = None, limit: int = 100, offset: int = 0
) -> list[SubjectRow]:
    """List subjects by code, optionally those whose code contains ``q`` (any case)."""
    query = select(SubjectRow).order_by(SubjectRow.code).limit(limit).offset(offset)
    if q:
        query = query.where(SubjectRow.code.ilike(f"%{_escape_like(q)}%", escape="\\"))
    return list(session.scalars(query))


def update_subject(
    session: Session, *, subject_id: int, changes: SubjectUpdate, actor: str
) -> SubjectRow:
    """Change the fields sent; audit the subject before and after."""
    subject = get_subject(session, subject_id=subject_id)
    before = snapshot(subject)
    values = changes.model_dump(exclude_unset=True)
    if "code" in values and _code_taken(session, values["code"], other_than=subject.id):
        raise _duplicate(values["code"])
    for name, value in values.items():
        setattr(subject, name, value)
    after = snapshot(subject)
    if after == before:
        return subject
    if after["code"] != before["code"]:
        subject.code_changed_at = utcnow()  # its devices' documents are re-issued from now
    try:
        session.flush()
    except IntegrityError:
        raise _duplicate(subject.code) from None
    audit.record(
        session,
        actor=actor,
        action="subject.updated",
        entity_type="subject",
        entity_id=subject.id,
        before=before,
        after=after,
    )
    return subject


def _by_subject(session: Session, query: Any) -> dict[int, Any]:
    return {row[0]: row[1] for row in session.execute(query)}


def summaries(session: Session, *, subject_ids: list[int]) -> dict[int, dict[str, Any]]:
    """Per subject: newest session, trial counts, approved set and proposals (one query each)."""
    if not subject_ids:
        return {}
    ids = list(subject_ids)
    last_session = _by_subject(
        session,
        select(VisitSessionRow.subject_id, func.max(VisitSessionRow.started_at))
        .where(VisitSessionRow.subject_id.in_(ids))
        .group_by(VisitSessionRow.subject_id),
    )
    trials = {  # subject id → (trials, the newest trial's start)
        subject_id: (count, newest)
        for subject_id, count, newest in session.execute(
            select(
                VisitSessionRow.subject_id, func.count(TrialRow.id), func.max(TrialRow.started_at)
            )
            .join(TrialRow, TrialRow.session_id == VisitSessionRow.id)
            .where(VisitSessionRow.subject_id.in_(ids))
            .group_by(VisitSessionRow.subject_id)
        )
    }
    labelled = _by_subject(
        session,
        select(VisitSessionRow.subject_id, func.count(distinct(TrialRow.id)))
        .join(TrialRow, TrialRow.session_id == VisitSessionRow.id)
        .join(LabelRow, LabelRow.trial_id == TrialRow.id)
        .where(VisitSessionRow.subject_id.in_(ids), LabelRow.deleted_at.is_(None))
        .group_by(VisitSessionRow.subject_id),
    )
    proposed = _by_subject(
        session,
        select(ThresholdSetRow.subject_id, func.count(ThresholdSetRow.id))
        .where(ThresholdSetRow.subject_id.in_(ids), ThresholdSetRow.status == "proposed")
        .group_by(ThresholdSetRow.subject_id),
    )
    approved = {
        row.subject_id: row
        for row in session.scalars(
            select(ThresholdSetRow).where(
                ThresholdSetRow.subject_id.in_(ids), ThresholdSetRow.status == "approved"
            )
        )
    }
    out: dict[int, dict[str, Any]] = {}
    for subject_id in ids:
        row = approved.get(subject_id)
        accuracy = None if row is None else (row.metrics or {}).get("after_overall_accuracy")
        out[subject_id] = {
            "last_session_at": last_session.get(subject_id),
            "last_trial_at": trials.get(subject_id, (0, None))[1],
            "trial_count": int(trials.get(subject_id, (0, None))[0]),
            "labelled_trial_count": int(labelled.get(subject_id, 0)),
            "approved_version": None if row is None else row.version,
            "approved_set_id": None if row is None else row.id,
            "approved_accuracy": float(accuracy) / 100.0
            if isinstance(accuracy, int | float)
            else None,
            "proposed_count": int(proposed.get(subject_id, 0)),
        }
    return out


def views(
    session: Session, found: list[SubjectRow], *, accuracy: bool = False
) -> list[dict[str, Any]]:
    """Subjects as the API shows them: their fields, their summary and (``accuracy``) the
    accuracy of what their device runs, which replays every labelled trial not cached yet."""
    summary = summaries(session, subject_ids=[s.id for s in found])
    measured = device_accuracy(session, subjects=found) if accuracy else {}
    return [
        {"id": s.id, "created_at": s.created_at}
        | snapshot(s)
        | summary[s.id]
        | {"accuracy": measured.get(s.id)}
        for s in found
    ]


def subject_view(
    session: Session, *, subject: SubjectRow, accuracy: bool = False
) -> dict[str, Any]:
    """One subject as the API shows it: its fields, its summary and (``accuracy``) its accuracy."""
    return views(session, [subject], accuracy=accuracy)[0]


def list_trials(
    session: Session, *, subject_id: int, limit: int | None = None, offset: int = 0
) -> list[dict[str, Any]]:
    """Every trial of a subject, oldest first, with its sample and (not deleted) label counts."""
    get_subject(session, subject_id=subject_id)
    samples = (
        select(func.coalesce(func.sum(SampleChunkRow.n_samples), 0))
        .where(SampleChunkRow.trial_id == TrialRow.id)
        .correlate(TrialRow)
        .scalar_subquery()
    )
    labels = (
        select(func.count(LabelRow.id))
        .where(LabelRow.trial_id == TrialRow.id, LabelRow.deleted_at.is_(None))
        .correlate(TrialRow)
        .scalar_subquery()
    )
    query = (
        select(TrialRow, samples.label("sample_count"), labels.label("label_count"))
        .join(VisitSessionRow, VisitSessionRow.id == TrialRow.session_id)
        .where(VisitSessionRow.subject_id == subject_id)
        .order_by(TrialRow.started_at, TrialRow.id)
        .limit(limit)
        .offset(offset)
    )
    fields = "id session_id number status name sample_rate_hz started_at stopped_at".split()
    return [
        {name: getattr(trial, name) for name in fields}
        | {"sample_count": int(sample_count or 0), "label_count": int(label_count or 0)}
        for trial, sample_count, label_count in session.execute(query)
    ]
