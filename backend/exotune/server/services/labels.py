"""Labels: idempotent creation by client_id, edits and soft deletes with history and audit."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from ..db.base import utcnow
from ..db.models import LabelEditRow, LabelRow, TrialRow, UserRow
from ..errors import ConflictError
from ..schemas.labels import LabelCreate, LabelUpdate
from . import audit
from .common import get_or_404
from .trial_rows import get_trial


def snapshot(label: LabelRow) -> dict[str, Any]:
    """What the edit history and the audit log record of a label."""
    return {
        "trial_id": label.trial_id,
        "client_id": label.client_id,
        "mode": label.mode,
        "pressed_t_s": label.pressed_t_s,
        "latency_correction_s": label.latency_correction_s,
        "t_s": label.t_s,
        "deleted": label.deleted_at is not None,
    }


def _by_client_id(session: Session, trial_id: int, client_id: str) -> LabelRow | None:
    return session.scalar(
        select(LabelRow).where(LabelRow.trial_id == trial_id, LabelRow.client_id == client_id)
    )


def _retry_of(label: LabelRow, label_in: LabelCreate) -> LabelRow:
    """The stored label if ``label_in`` repeats it, else 409."""
    same = (
        label.deleted_at is None
        and label.mode == label_in.mode.value
        and label.pressed_t_s == label_in.t_s
        and label.latency_correction_s == label_in.latency_correction_s
    )
    if not same:
        state = "was deleted" if label.deleted_at is not None else "has different values"
        raise ConflictError(
            f"The label with client_id {label.client_id!r} on trial {label.trial_id} {state}; "
            "a new label needs a new client_id."
        )
    return label


def _changed(
    session: Session,
    label: LabelRow,
    trial: TrialRow,
    before: dict[str, Any] | None,
    *,
    actor_id: int | None,
    actor: str,
    action: str,
) -> None:
    """Keep the edit, bump the trial's label revision and audit it."""
    after = snapshot(label)
    session.add(LabelEditRow(label_id=label.id, actor_id=actor_id, before=before, after=after))
    trial.label_revision += 1
    audit.record(
        session,
        actor=actor,
        action=action,
        entity_type="label",
        entity_id=label.id,
        before=before,
        after=after,
    )


def create_label(
    session: Session, *, trial_id: int, label_in: LabelCreate, user_id: int, actor: str
) -> tuple[LabelRow, bool]:
    """Create a label; return it and whether it is new (False: a retry of the same label)."""
    trial = get_trial(session, trial_id=trial_id)
    existing = _by_client_id(session, trial.id, label_in.client_id)
    if existing is not None:
        return _retry_of(existing, label_in), False
    label = LabelRow(
        trial_id=trial.id,
        client_id=label_in.client_id,
        mode=label_in.mode.value,
        pressed_t_s=label_in.t_s,
        latency_correction_s=label_in.latency_correction_s,
        t_s=label_in.t_s - label_in.latency_correction_s,
        created_by=user_id,
    )
    try:
        with session.begin_nested():
            session.add(label)
    except IntegrityError:  # a concurrent retry with the same client_id committed first
        concurrent = _by_client_id(session, trial.id, label_in.client_id)
        if concurrent is None:
            raise
        return _retry_of(concurrent, label_in), False
    _changed(session, label, trial, None, actor_id=user_id, actor=actor, action="label.created")
    return label, True


def list_labels(
    session: Session,
    *,
    trial_id: int,
    include_deleted: bool = False,
    limit: int | None = None,
    offset: int = 0,
) -> list[LabelRow]:
    """The trial's labels by corrected time: those not deleted, or all of them (or a page)."""
    get_trial(session, trial_id=trial_id)
    query = select(LabelRow).where(LabelRow.trial_id == trial_id)
    if not include_deleted:
        query = query.where(LabelRow.deleted_at.is_(None))
    return list(
        session.scalars(query.order_by(LabelRow.t_s, LabelRow.id).limit(limit).offset(offset))
    )


def _action(before: dict[str, Any] | None, after: dict[str, Any] | None) -> str:
    if before is None:
        return "created"
    if (after or {}).get("deleted") and not before.get("deleted"):
        return "deleted"
    return "updated"


def label_history(
    session: Session, *, label_id: int, limit: int | None = None, offset: int = 0
) -> list[dict[str, Any]]:
    """The label's edits, oldest first: creation, changes and deletion, each with its actor."""
    label = get_label(session, label_id=label_id)
    rows = session.execute(
        select(LabelEditRow, UserRow.email)
        .outerjoin(UserRow, UserRow.id == LabelEditRow.actor_id)
        .where(LabelEditRow.label_id == label.id)
        .order_by(LabelEditRow.id)
    ).all()
    history = [
        {
            "at": edit.at,
            "action": _action(edit.before, edit.after),
            "actor_id": edit.actor_id,
            "actor_email": email,
            "before": edit.before,
            "after": edit.after,
        }
        for edit, email in rows
    ]
    if not history or history[0]["before"] is not None:
        # A label imported before imports recorded the creation edit: rebuild that entry
        # from the label (its values then are the first edit's "before", or its values now).
        creator = session.get(UserRow, label.created_by) if label.created_by is not None else None
        first = history[0]["before"] if history else snapshot(label)
        history.insert(
            0,
            {
                "at": label.created_at,
                "action": "created",
                "actor_id": label.created_by,
                "actor_email": None if creator is None else creator.email,
                "before": None,
                "after": first,
            },
        )
    # Paged here, not in SQL: the rebuilt creation entry is not a row (a label has few edits).
    return history[offset:] if limit is None else history[offset : offset + limit]


def get_label(session: Session, *, label_id: int) -> LabelRow:
    """The label with this id, or 404."""
    return get_or_404(session, LabelRow, label_id, "label")


def update_label(
    session: Session, *, label_id: int, changes: LabelUpdate, user_id: int, actor: str
) -> LabelRow:
    """Change the fields sent and recompute the corrected time; keep the edit."""
    label = get_label(session, label_id=label_id)
    if label.deleted_at is not None:
        raise ConflictError(f"Label {label.id} was deleted; it cannot be edited.")
    before = snapshot(label)
    values = changes.model_dump(exclude_unset=True)
    if "t_s" in values:
        label.pressed_t_s = values["t_s"]
    if "mode" in values:
        label.mode = values["mode"].value
    if "latency_correction_s" in values:
        label.latency_correction_s = values["latency_correction_s"]
    label.t_s = label.pressed_t_s - label.latency_correction_s
    if snapshot(label) == before:
        return label
    trial = session.get_one(TrialRow, label.trial_id)
    _changed(session, label, trial, before, actor_id=user_id, actor=actor, action="label.updated")
    return label


def delete_label(session: Session, *, label_id: int, user_id: int, actor: str) -> None:
    """Soft-delete a label (deleting it again changes nothing); keep the edit."""
    label = get_label(session, label_id=label_id)
    if label.deleted_at is not None:
        return
    before = snapshot(label)
    label.deleted_at = utcnow()
    trial = session.get_one(TrialRow, label.trial_id)
    _changed(session, label, trial, before, actor_id=user_id, actor=actor, action="label.deleted")
