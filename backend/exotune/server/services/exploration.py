"""Exploration trials: a proposed set signed for one trial only (docs/personalization.md).

The one way a candidate reaches a device (issue 19, item 4). Off unless
``EXOTUNE_EXPLORATION_TRIALS=true``. A clinician grants a proposed, in-Ω set of the session's
subject for the session's *next* trial, with the signature an approval needs (the same
``If-Match``, four-eyes, password and throttling checks: ``approvals.check_signer``). The grant
is ``pending`` until that trial starts, for ``EXOTUNE_EXPLORATION_PENDING_TTL_S`` at most
(``bind_before``); then it is bound to it (``in_force``): the twin serves, beside the approved
set's document, a *single-trial document* — the usual fields plus a signed ``scope`` naming
the trial, the session, ``not_after`` and ``max_duration_s`` — only while that trial records,
``not_after`` has not passed, the set is still proposed and the subject's approved set is the
one it was signed beside (``approved_set_id``). The trial's stop ends it (``done``), so do a
clinician's revoke and the rejection of its set (``revoked``), the time limits, another
trial's start, the session's end and the approval of any set of the subject (``expired``;
services/exploration_end.py, the one writer of an end). Every grant, start, end and refusal is
audited.

The device client enforces the scope on its side (exotune.device.applier, docs/device-channel.md
section 4): it never keeps such a document as last-known-good and reverts to the approved set
at the trial's stop, at the limit and when it loses the server.
"""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from ...core.types import ThresholdSet
from ...device import document as documents
from ..db.base import utcnow
from ..db.engine import begin_write
from ..db.models import (
    DeviceRow,
    ExplorationGrantRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
    UserRow,
    VisitSessionRow,
)
from ..errors import ConflictError, ForbiddenError, InvalidInputError
from ..settings import Settings
from . import approvals, audit, exploration_end, set_documents
from .common import get_or_404
from .signing import SigningKey
from .threshold_sets import get_set, lock_subject

REFUSED = "exploration.grant_refused"
OFF = (
    "Exploration trials are off on this server: a proposed set reaches a device only once "
    "approved. An administrator turns them on with EXOTUNE_EXPLORATION_TRIALS=true "
    "(docs/personalization.md, Exploration trials)."
)
ENDED = ("done", "revoked", "expired")


def require_enabled(settings: Settings) -> None:
    """403 unless the server lets clinicians sign exploration trials."""
    if not settings.exploration_trials:
        raise ForbiddenError(OFF)


def _require_session_ready(session: Session, visit: VisitSessionRow) -> DeviceRow:
    """The session takes a grant: open, with a device, no trial recording, no pending grant."""
    if visit.ended_at is not None:
        raise ConflictError(f"Session {visit.id} has ended; exploration trials need an open one.")
    if visit.device_id is None:
        raise ConflictError(
            f"Session {visit.id} has no device: an exploration trial runs on a device."
        )
    recording = session.scalar(
        select(TrialRow.number).where(
            TrialRow.session_id == visit.id, TrialRow.status == "recording"
        )
    )
    if recording is not None:
        raise ConflictError(
            f"Trial {recording} of session {visit.id} is recording: an exploration grant is for "
            "the session's next trial; stop that trial first."
        )
    pending = _pending_of(session, visit.id)
    # One pending past bind_before does not count: grant() ends it under the lock.
    if pending is not None and not exploration_end.unbound_too_long(pending):
        raise ConflictError(
            f"Session {visit.id} has a pending exploration grant already (id {pending.id}); "
            "revoke it first to grant another set."
        )
    return session.get_one(DeviceRow, visit.device_id)


def _pending_of(session: Session, session_id: int) -> ExplorationGrantRow | None:
    return session.scalar(
        select(ExplorationGrantRow).where(
            ExplorationGrantRow.session_id == session_id, ExplorationGrantRow.status == "pending"
        )
    )


def approved_set_id(session: Session, subject_id: int) -> int | None:
    """The id of the subject's approved set now (None: it runs the Table I defaults)."""
    return session.scalar(
        select(ThresholdSetRow.id).where(
            ThresholdSetRow.subject_id == subject_id, ThresholdSetRow.status == "approved"
        )
    )


def _require_fits(row: ThresholdSetRow, visit: VisitSessionRow, device: DeviceRow) -> None:
    """The set is of the session's subject, inside Ω and made for the session's device."""
    if row.subject_id != visit.subject_id:
        raise ConflictError(
            f"Threshold set {row.id} is of another subject than session {visit.id}: an "
            "exploration trial runs a set of the session's own subject."
        )
    try:
        thresholds = ThresholdSet.from_dict(row.document).validate()
    except ValueError as exc:
        raise InvalidInputError(f"Threshold set {row.id} cannot be explored: {exc}.") from None
    if thresholds.exo_model != device.exo_model:
        raise ConflictError(
            f"Threshold set {row.id} is for a {thresholds.exo_model} exoskeleton, but session "
            f"{visit.id}'s device {device.serial} is a {device.exo_model}."
        )


def grant(
    session: Session,
    *,
    set_id: int,
    session_id: int,
    user: UserRow,
    password: str,
    if_match: int,
    max_duration_s: int,
    settings: Settings,
    limits: approvals.SignatureLimits | None = None,
) -> ExplorationGrantRow:
    """Sign a proposed set for the session's next trial only (an electronic signature)."""
    require_enabled(settings)
    row = get_set(session, set_id=set_id)
    visit = get_or_404(session, VisitSessionRow, session_id, "session")
    device = _require_session_ready(session, visit)
    _require_fits(row, visit, device)
    approvals.check_signer(
        session,
        row,
        user=user,
        password=password,
        if_match=if_match,
        limits=limits,
        allow_self_approval=settings.allow_self_approval,
        refused=REFUSED,
    )
    lock_subject(session, row.subject_id)  # SQLite: the write lock; PostgreSQL: the subject
    visit = session.get_one(
        VisitSessionRow, session_id, with_for_update=True, populate_existing=True
    )
    session.refresh(row)
    if row.status != "proposed":
        raise ConflictError(f"Threshold set {row.id} is {row.status} now; reload and decide again.")
    approvals.require_current(session, row, if_match)  # again, under the lock
    stale = _pending_of(session, visit.id)
    if stale is not None and exploration_end.unbound_too_long(stale):
        reason = exploration_end.unbound_reason(stale)
        exploration_end.end(
            session, stale, status="expired", reason=reason, actor=audit.actor_of(user=user)
        )
    device = _require_session_ready(session, visit)
    now = utcnow()
    found = ExplorationGrantRow(
        threshold_set_id=row.id,
        session_id=visit.id,
        status="pending",
        max_duration_s=max_duration_s,
        granted_by=user.id,
        granted_at=now,
        # Signed beside this approved set (under the subject's lock): it binds only beside it.
        approved_set_id=approved_set_id(session, row.subject_id),
        bind_before=now + timedelta(seconds=settings.exploration_pending_ttl_s),
    )
    session.add(found)
    try:
        session.flush()
    except IntegrityError:  # another grant of this session committed first
        raise ConflictError(
            f"Session {visit.id} got another exploration grant just now; reload."
        ) from None
    audit.record(
        session,
        actor=audit.actor_of(user=user),
        action="exploration.granted",
        entity_type="exploration_grant",
        entity_id=found.id,
        after={
            "threshold_set_id": row.id,
            "version": row.version,
            "session_id": visit.id,
            "device_serial": device.serial,
            "max_duration_s": max_duration_s,
            "approved_set_id": found.approved_set_id,
            "bind_before": audit.format_time(found.bind_before),
        },
    )
    return found


def get_grant(session: Session, *, grant_id: int) -> ExplorationGrantRow:
    """The grant with this id, or 404."""
    return get_or_404(session, ExplorationGrantRow, grant_id, "exploration grant")


def revoke(session: Session, *, grant_id: int, user: UserRow) -> ExplorationGrantRow:
    """A clinician ends a pending or in-force grant (409 when it has ended already)."""
    found = get_grant(session, grant_id=grant_id)
    if begin_write(session):  # SQLite: the write lock before reading it again
        session.refresh(found)
    else:
        session.refresh(found, with_for_update=True)
    if found.status in ENDED:
        raise ConflictError(
            f"Exploration grant {found.id} is {found.status} already ({found.end_reason})."
        )
    if not exploration_end.end(
        session,
        found,
        status="revoked",
        reason=f"revoked by {user.email}",
        actor=audit.actor_of(user=user),
    ):
        raise ConflictError(f"Exploration grant {found.id} changed meanwhile; reload.")
    return found


# ----- the trial's life -------------------------------------------------------------------


def on_trial_started(session: Session, *, trial: TrialRow, actor: str) -> None:
    """Bind the session's pending grant to this trial (and end one still in force)."""
    in_force = session.scalars(
        select(ExplorationGrantRow)
        .where(
            ExplorationGrantRow.session_id == trial.session_id,
            ExplorationGrantRow.status == "in_force",
        )
        .with_for_update()
    ).all()
    for old in in_force:
        exploration_end.end(
            session, old, status="expired", reason=f"trial {trial.number} started", actor=actor
        )
    found = session.scalar(
        select(ExplorationGrantRow)
        .where(
            ExplorationGrantRow.session_id == trial.session_id,
            ExplorationGrantRow.status == "pending",
        )
        .with_for_update()
    )
    if found is None:
        return
    if exploration_end.unbound_too_long(found):
        reason = exploration_end.unbound_reason(found)
        exploration_end.end(session, found, status="expired", reason=reason, actor=actor)
        return
    row = session.get_one(ThresholdSetRow, found.threshold_set_id, populate_existing=True)
    visit = session.get_one(VisitSessionRow, trial.session_id)
    try:
        unsigned = _unsigned(session, found, row=row, visit=visit, trial=trial)
    except ValueError as exc:
        exploration_end.end(
            session, found, status="expired", reason=f"not signed: {exc}", actor=actor
        )
        return
    found.status, found.trial_id = "in_force", trial.id
    found.started_at = trial.started_at
    found.document = unsigned
    session.flush()
    audit.record(
        session,
        actor=actor,
        action="exploration.started",
        entity_type="exploration_grant",
        entity_id=found.id,
        before={"status": "pending"},
        after={
            "status": "in_force",
            "trial_id": trial.id,
            "threshold_set_id": row.id,
            "not_after": unsigned["scope"]["single_trial"]["not_after"],
        },
    )


def on_trial_stopped(session: Session, *, trial: TrialRow, actor: str) -> None:
    """The trial's stop ends its grant (``done``)."""
    found = session.scalar(
        select(ExplorationGrantRow)
        .where(ExplorationGrantRow.trial_id == trial.id, ExplorationGrantRow.status == "in_force")
        .with_for_update()
    )
    if found is None:
        return
    limit = exploration_end.not_after_of(found)
    if limit is not None and utcnow() >= limit:
        reason = f"max_duration_s ({found.max_duration_s} s) passed before the trial stopped"
        exploration_end.end(session, found, status="expired", reason=reason, actor=actor)
    else:
        exploration_end.end(session, found, status="done", reason="the trial stopped", actor=actor)


def on_session_ended(session: Session, *, visit: VisitSessionRow, actor: str) -> None:
    """A pending grant of an ended session never runs (``expired``)."""
    found = session.scalar(
        select(ExplorationGrantRow)
        .where(
            ExplorationGrantRow.session_id == visit.id,
            ExplorationGrantRow.status.in_(("pending", "in_force")),
        )
        .with_for_update()
    )
    if found is not None:
        exploration_end.end(
            session, found, status="expired", reason="the session ended", actor=actor
        )


def _unsigned(
    session: Session,
    found: ExplorationGrantRow,
    *,
    row: ThresholdSetRow,
    visit: VisitSessionRow,
    trial: TrialRow,
) -> dict[str, Any]:
    """The single-trial document to sign; ValueError says why this set must not be signed."""
    _require_still_signable(session, found, row)
    device = session.get_one(DeviceRow, visit.device_id)
    subject = session.get_one(SubjectRow, visit.subject_id)
    signer = session.get_one(UserRow, found.granted_by) if found.granted_by else None
    started = trial.started_at
    not_after = started + timedelta(seconds=found.max_duration_s)
    document = set_documents.unsigned(
        subject=subject,
        device=device,
        version=row.version,
        set_id=row.id,
        thresholds=set_documents.fitting(row.document, device),  # Ω and model, checked again
        approved_by=signer.email if signer else None,
        approved_at=audit.format_time(found.granted_at),
        meaning=(
            f"for one exploration trial only (trial {trial.number}, id {trial.id}, of session "
            f"{visit.id}): not approved for use"
        ),
        issued_at=audit.format_time(started),
    )
    document[documents.SCOPE] = {
        documents.SINGLE_TRIAL: {
            "grant_id": found.id,
            "trial_id": trial.id,
            "session_id": visit.id,
            "not_after": audit.format_time(not_after),
            "max_duration_s": found.max_duration_s,
        }
    }
    return document


def _require_still_signable(
    session: Session, found: ExplorationGrantRow, row: ThresholdSetRow
) -> None:
    """ValueError unless the set is proposed and the approved set is the one it was signed beside.

    Checked when the grant binds and on every twin read of its document (the second guard
    behind services/exploration_end.py, which ends such a grant when it happens).
    """
    if row.status != "proposed":
        raise ValueError(f"threshold set {row.id} is {row.status}, not proposed")
    now = approved_set_id(session, row.subject_id)
    if now != found.approved_set_id:
        raise ValueError(
            f"{exploration_end.APPROVED_CHANGED} (set {_name(found.approved_set_id)} when it "
            f"was granted, set {_name(now)} now)"
        )


def _name(set_id: int | None) -> str:
    return "none: the defaults" if set_id is None else str(set_id)


def in_force_document(
    session: Session, *, visit: VisitSessionRow, trial_id: int | None, key: SigningKey
) -> dict[str, Any] | None:
    """The signed single-trial document the twin serves now, or None.

    Only for the session's recording trial, before ``not_after``, while the set is still
    proposed and the subject's approved set is the one the grant was signed beside. A grant
    whose time is up is no longer served; it is ended (``expired``) when its trial stops.
    """
    if trial_id is None:
        return None
    found = session.scalar(
        select(ExplorationGrantRow).where(
            ExplorationGrantRow.trial_id == trial_id, ExplorationGrantRow.status == "in_force"
        )
    )
    if found is None or found.document is None or found.session_id != visit.id:
        return None
    limit = exploration_end.not_after_of(found)
    if limit is not None and utcnow() >= limit:
        return None  # ended (expired) and audited at the trial's stop: a twin read writes nothing
    try:  # rejected or approved meanwhile, or another set approved: never served
        _require_still_signable(
            session, found, session.get_one(ThresholdSetRow, found.threshold_set_id)
        )
    except ValueError:
        return None  # the decision that did it ended the grant (exploration_end)
    return key.sign(found.document)
