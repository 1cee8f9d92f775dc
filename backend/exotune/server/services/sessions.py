"""Sessions (visits) and their trials: open, list, end; start, stop, received and missing seqs."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from .. import authz
from ..db.base import utcnow
from ..db.models import (
    DeviceRow,
    LabelRow,
    SampleChunkRow,
    SubjectRow,
    TrialRow,
    UserRow,
    VisitSessionRow,
)
from ..errors import ConflictError, NotFoundError
from ..schemas.trials import SessionCreate
from . import audit, exploration, personalization_end
from .common import get_or_404
from .trial_rows import get_trial, missing_seqs, seq_ranges, time_origin_s


def create_session(
    session: Session, *, session_in: SessionCreate, user_id: int, actor: str
) -> VisitSessionRow:
    """Open a session of a known subject, optionally with a known device (a clinician's call)."""
    get_or_404(session, SubjectRow, session_in.subject_id, "subject")
    if session_in.device_id is not None:
        device = session.scalar(
            select(DeviceRow).where(DeviceRow.id == session_in.device_id).with_for_update()
        )
        if device is None:
            raise NotFoundError(f"There is no device with id {session_in.device_id}.")
        authz.require_device_binding(session.get_one(UserRow, user_id), device_serial=device.serial)
        # One subject wears a device at a time: the device twin follows its open session,
        # so a second open session would make the device's thresholds ambiguous.
        busy = session.scalar(
            select(VisitSessionRow).where(
                VisitSessionRow.device_id == device.id, VisitSessionRow.ended_at.is_(None)
            )
        )
        if busy is not None:
            code = session.get_one(SubjectRow, busy.subject_id).code
            raise ConflictError(
                f"Device {device.serial} is in session {busy.id} (subject {code}), which has "
                f"not ended; end that session first."
            )
    visit = VisitSessionRow(
        subject_id=session_in.subject_id, device_id=session_in.device_id, created_by=user_id
    )
    session.add(visit)
    session.flush()
    audit.record(
        session,
        actor=actor,
        action="session.created",
        entity_type="session",
        entity_id=visit.id,
        after=session_in.model_dump(),
    )
    return visit


def get_session(session: Session, *, session_id: int) -> VisitSessionRow:
    """The session with this id, or 404."""
    return get_or_404(session, VisitSessionRow, session_id, "session")


def list_sessions(
    session: Session,
    *,
    subject_id: int | None = None,
    device_id: int | None = None,
    is_open: bool | None = None,
    limit: int = 100,
    offset: int = 0,
) -> list[dict[str, Any]]:
    """Sessions newest first, with subject code, serial, trial count.

    Optionally only one subject's, one device's, and only open (or only ended) ones.
    """
    if subject_id is not None:
        get_or_404(session, SubjectRow, subject_id, "subject")
    if device_id is not None:
        get_or_404(session, DeviceRow, device_id, "device")
    trial_count = (
        select(func.count(TrialRow.id))
        .where(TrialRow.session_id == VisitSessionRow.id)
        .correlate(VisitSessionRow)
        .scalar_subquery()
    )
    query = (
        select(
            VisitSessionRow,
            SubjectRow.code.label("subject_code"),
            DeviceRow.serial.label("device_serial"),
            trial_count.label("trial_count"),
        )
        .join(SubjectRow, SubjectRow.id == VisitSessionRow.subject_id)
        .outerjoin(DeviceRow, DeviceRow.id == VisitSessionRow.device_id)
        .order_by(VisitSessionRow.started_at.desc(), VisitSessionRow.id.desc())
        .limit(limit)
        .offset(offset)
    )
    if subject_id is not None:
        query = query.where(VisitSessionRow.subject_id == subject_id)
    if device_id is not None:
        query = query.where(VisitSessionRow.device_id == device_id)
    if is_open is not None:
        ended = (
            VisitSessionRow.ended_at.is_(None) if is_open else VisitSessionRow.ended_at.is_not(None)
        )
        query = query.where(ended)
    fields = "id subject_id device_id created_by started_at ended_at".split()
    return [
        {name: getattr(visit, name) for name in fields}
        | {"subject_code": code, "device_serial": serial, "trial_count": count}
        for visit, code, serial, count in session.execute(query)
    ]


def _locked(session: Session, *, session_id: int) -> VisitSessionRow:
    """The session with this id, its row locked until commit, or 404."""
    # The lock serializes ending a session with starting or importing a trial in it
    # (PostgreSQL; SQLite has one writer at a time and renders no FOR UPDATE).
    visit = session.get(VisitSessionRow, session_id, with_for_update=True, populate_existing=True)
    if visit is None:
        raise NotFoundError(f"There is no session with id {session_id}.")
    return visit


def open_session(session: Session, *, session_id: int) -> VisitSessionRow:
    """The session, locked, if it has not ended (404 unknown, 409 ended): it takes new trials."""
    visit = _locked(session, session_id=session_id)
    if visit.ended_at is not None:
        raise ConflictError(
            f"Session {visit.id} ended at {audit.format_time(visit.ended_at)}; open a new session."
        )
    return visit


def end_session(session: Session, *, session_id: int, actor: str) -> VisitSessionRow:
    """End a session that has no recording trial; it then takes no new trials."""
    visit = _locked(session, session_id=session_id)
    if visit.ended_at is not None:
        raise ConflictError(
            f"Session {visit.id} already ended at {audit.format_time(visit.ended_at)}."
        )
    recording = session.scalar(
        select(TrialRow)
        .where(TrialRow.session_id == visit.id, TrialRow.status == "recording")
        .order_by(TrialRow.number)
        .limit(1)
    )
    if recording is not None:
        raise ConflictError(
            f"Session {visit.id} cannot end while trial {recording.number} (id {recording.id}) "
            f"is recording; stop trial {recording.number} first."
        )
    visit.ended_at = utcnow()
    exploration.on_session_ended(session, visit=visit, actor=actor)
    audit.record(
        session,
        actor=actor,
        action="session.ended",
        entity_type="session",
        entity_id=visit.id,
        before={"ended_at": None},
        after={"ended_at": audit.format_time(visit.ended_at)},
    )
    personalization_end.end_runs(session, reason="session_ended", actor=actor, session_id=visit.id)
    return visit


def list_trials(session: Session, *, session_id: int) -> list[TrialRow]:
    """The trials of a session, by number."""
    return list(
        session.scalars(
            select(TrialRow).where(TrialRow.session_id == session_id).order_by(TrialRow.number)
        )
    )


def new_trial(session: Session, *, visit: VisitSessionRow, status: str, **values: Any) -> TrialRow:
    """Add the next-numbered trial of a session (409 if a concurrent request took the number)."""
    last = session.scalar(select(func.max(TrialRow.number)).where(TrialRow.session_id == visit.id))
    trial = TrialRow(session_id=visit.id, number=(last or 0) + 1, status=status, **values)
    session.add(trial)
    try:
        session.flush()
    except IntegrityError:
        raise ConflictError("Another trial was started in this session just now; retry.") from None
    return trial


def start_trial(session: Session, *, session_id: int, actor: str) -> TrialRow:
    """Start the next trial of a session that has not ended (status ``recording``)."""
    visit = open_session(session, session_id=session_id)
    trial = new_trial(session, visit=visit, status="recording")
    audit.record(
        session,
        actor=actor,
        action="trial.started",
        entity_type="trial",
        entity_id=trial.id,
        after={"session_id": visit.id, "number": trial.number},
    )
    exploration.on_trial_started(session, trial=trial, actor=actor)
    return trial


def stop_trial(session: Session, *, trial_id: int, actor: str) -> TrialRow:
    """Stop a recording trial; stopping a stopped trial again changes nothing."""
    trial = get_trial(session, trial_id=trial_id)
    if trial.status == "stopped":
        return trial
    if trial.status != "recording":
        raise ConflictError(f"Trial {trial.id} is {trial.status}, not recording: it cannot stop.")
    trial.status, trial.stopped_at = "stopped", utcnow()
    audit.record(
        session,
        actor=actor,
        action="trial.stopped",
        entity_type="trial",
        entity_id=trial.id,
        before={"status": "recording"},
        after={"status": "stopped"},
    )
    exploration.on_trial_stopped(session, trial=trial, actor=actor)
    return trial


def trial_summary(session: Session, *, trial_id: int) -> dict[str, Any]:
    """A trial's metadata with chunk and sample counts, received and missing seqs, labels."""
    trial = get_trial(session, trial_id=trial_id)
    rows = session.execute(
        select(SampleChunkRow.seq, SampleChunkRow.n_samples, SampleChunkRow.t0_s)
        .where(SampleChunkRow.trial_id == trial.id)
        .order_by(SampleChunkRow.seq)
    ).all()
    seqs = [seq for seq, _, _ in rows]
    first_sample_s = min((float(t0) for _, _, t0 in rows), default=None)
    labels = session.scalar(
        select(func.count())
        .select_from(LabelRow)
        .where(LabelRow.trial_id == trial.id, LabelRow.deleted_at.is_(None))
    )
    fields = (
        "id session_id number status name sample_rate_hz file_metadata label_revision "
        "started_at stopped_at labels_done_at"
    ).split()
    return {name: getattr(trial, name) for name in fields} | {
        "time_origin_s": time_origin_s(trial, first_sample_s),
        "chunk_count": len(rows),
        "sample_count": sum(n for _, n, _ in rows),
        "received_seqs": seq_ranges(seqs),
        "missing_seqs": missing_seqs(seqs),
        "label_count": labels or 0,
    }
