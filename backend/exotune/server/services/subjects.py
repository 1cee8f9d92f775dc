"""Subjects: pseudonymous codes (unique), exoskeleton model, optional body data."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from ..db.models import Subject
from ..errors import ConflictError
from ..schemas.subjects import SubjectCreate, SubjectUpdate
from . import audit
from .common import get_or_404

FIELDS = ("code", "exo_model", "height_cm", "weight_kg", "notes")


def snapshot(subject: Subject) -> dict[str, Any]:
    """What the audit log records of a subject."""
    return {name: getattr(subject, name) for name in FIELDS}


def _duplicate(code: str) -> ConflictError:
    return ConflictError(f"A subject with the code {code!r} already exists.")


def _code_taken(session: Session, code: str, *, other_than: int | None = None) -> bool:
    query = select(Subject.id).where(Subject.code == code)
    if other_than is not None:
        query = query.where(Subject.id != other_than)
    return session.scalar(query) is not None


def create_subject(session: Session, *, subject_in: SubjectCreate, actor: str) -> Subject:
    """Create a subject with a new, unique code."""
    if _code_taken(session, subject_in.code):
        raise _duplicate(subject_in.code)
    subject = Subject(**subject_in.model_dump())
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


def get_subject(session: Session, *, subject_id: int) -> Subject:
    """The subject with this id, or 404."""
    return get_or_404(session, Subject, subject_id, "subject")


def _escape_like(text: str) -> str:
    return text.replace("\\", "\\\\").replace("%", "\\%").replace("_", "\\_")


def list_subjects(
    session: Session, *, q: str | None = None, limit: int = 100, offset: int = 0
) -> list[Subject]:
    """List subjects by code, optionally those whose code contains ``q`` (any case)."""
    query = select(Subject).order_by(Subject.code).limit(limit).offset(offset)
    if q:
        query = query.where(Subject.code.ilike(f"%{_escape_like(q)}%", escape="\\"))
    return list(session.scalars(query))


def update_subject(
    session: Session, *, subject_id: int, changes: SubjectUpdate, actor: str
) -> Subject:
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
