"""Personalization runs (docs/personalization.md): start, stop, list, labels done, a step's end.

A run belongs to an open session; at most one is active per session (a partial unique
index refuses a second whatever races past the check). How a run ends is
:mod:`.personalization_end`'s (the one writer of its status); when a step is due and what
its job continues from is :mod:`.personalization_steps`'; :func:`step_succeeded` is what the
job runner calls when a step's job succeeded (its candidate, its budget).
"""

from __future__ import annotations

from sqlalchemy import select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from ...core.tuning import METHODS
from ...core.types import Pair
from ..db.base import utcnow
from ..db.engine import begin_write
from ..db.models import (
    PersonalizationRunRow,
    PersonalizationStepRow,
    TrialRow,
    TuningJobRow,
    UserRow,
)
from ..errors import ConflictError, InvalidInputError
from ..schemas.personalization import RunCreate
from . import audit
from .common import get_or_404
from .jobs import ALL_PAIRS
from .personalization_end import end_run, run_snapshot
from .personalization_steps import evaluations_of, lock_run, run_pairs, step_of_job
from .sessions import get_session as get_visit
from .sessions import open_session
from .subjects import get_subject
from .threshold_sets import base_thresholds
from .trial_rows import get_trial


def parse_pairs(pairs: list[str] | str) -> list[str]:
    """The stored spelling of the requested pairs, in Pair order ("all": the three)."""
    asked = [pairs] if isinstance(pairs, str) else list(pairs)
    if not asked:
        raise InvalidInputError('Name at least one pair, or "all" for the three.')
    if any(p.strip().lower() == ALL_PAIRS for p in asked):
        if len(asked) > 1:
            raise InvalidInputError(f'"all" already names every pair; got {asked}.')
        return [p.value for p in Pair]
    parsed = []
    for text in asked:
        try:
            parsed.append(Pair.parse(text))
        except ValueError:
            options = [p.value for p in Pair]
            raise InvalidInputError(
                f'Unknown pair {text!r}; use one of {options}, or "all".'
            ) from None
    if len(set(parsed)) != len(parsed):
        raise InvalidInputError(f"A pair is named twice: {asked}.")
    return [p.value for p in Pair if p in parsed]


def _active_run(session: Session, session_id: int) -> PersonalizationRunRow | None:
    return session.scalar(
        select(PersonalizationRunRow).where(
            PersonalizationRunRow.session_id == session_id,
            PersonalizationRunRow.status == "active",
        )
    )


def start_run(
    session: Session, *, session_id: int, run_in: RunCreate, user: UserRow
) -> PersonalizationRunRow:
    """Start a run on an open session that has none active (409 otherwise)."""
    method = run_in.method.strip().lower()
    if method not in METHODS:
        raise InvalidInputError(f"Unknown method {run_in.method!r}; use one of {list(METHODS)}.")
    pairs = parse_pairs(run_in.pairs)
    begin_write(session)  # SQLite: the check and the insert under one write lock
    visit = open_session(session, session_id=session_id)  # 404, 409 ended; PostgreSQL: locked
    subject = get_subject(session, subject_id=visit.subject_id)
    base_thresholds(session, subject=subject)  # 422 now when the exoskeleton has no defaults
    if (active := _active_run(session, visit.id)) is not None:
        raise ConflictError(
            f"Session {visit.id} has an active personalization run already (run {active.id}); "
            "stop it before starting another."
        )
    run = PersonalizationRunRow(
        session_id=visit.id,
        subject_id=subject.id,
        method=method,
        pairs=pairs,
        budget_per_pair=run_in.budget_per_pair,
        step_iterations=run_in.step_iterations,
        quiet_s=run_in.quiet_s,
        status="active",
        created_by=user.id,
    )
    session.add(run)
    try:
        with session.begin_nested():
            session.flush()
    except IntegrityError:
        raise ConflictError(
            f"Session {visit.id} got an active personalization run just now; reload it."
        ) from None
    audit.record(
        session,
        actor=audit.actor_of(user=user),
        action="personalization_run.started",
        entity_type="personalization_run",
        entity_id=run.id,
        after=run_snapshot(run),
    )
    return run


def get_run(session: Session, *, run_id: int) -> PersonalizationRunRow:
    """The run with this id, or 404."""
    return get_or_404(session, PersonalizationRunRow, run_id, "personalization run")


def list_runs(
    session: Session, *, session_id: int, limit: int = 100, offset: int = 0
) -> list[PersonalizationRunRow]:
    """A page of a session's runs, newest first (404 for an unknown session)."""
    get_visit(session, session_id=session_id)
    return list(
        session.scalars(
            select(PersonalizationRunRow)
            .where(PersonalizationRunRow.session_id == session_id)
            .order_by(PersonalizationRunRow.created_at.desc(), PersonalizationRunRow.id.desc())
            .limit(limit)
            .offset(offset)
        )
    )


def stop_run(session: Session, *, run_id: int, user: UserRow) -> PersonalizationRunRow:
    """The clinician's stop (409 when the run has ended)."""
    begin_write(session)
    run = get_run(session, run_id=run_id)
    session.refresh(run, with_for_update=True)
    if not end_run(
        session, run, reason="stopped", actor=audit.actor_of(user=user), user_id=user.id
    ):
        raise ConflictError(
            f"Personalization run {run.id} ended already ({run.end_reason}); nothing to stop."
        )
    return run


def labels_done(session: Session, *, trial_id: int, user: UserRow) -> TrialRow:
    """Mark a stopped trial's labels complete (a run steps on it); again: no change."""
    trial = get_trial(session, trial_id=trial_id)
    if trial.status == "recording":
        raise ConflictError(
            f"Trial {trial.id} is still recording: stop it before marking its labels done."
        )
    # Conditional: of concurrent marks, one sets the time and is audited.
    marked = session.execute(
        update(TrialRow)
        .where(TrialRow.id == trial.id, TrialRow.labels_done_at.is_(None))
        .values(labels_done_at=utcnow())
        .execution_options(synchronize_session=False)
    )
    session.refresh(trial)
    if getattr(marked, "rowcount", 0) and trial.labels_done_at is not None:
        audit.record(
            session,
            actor=audit.actor_of(user=user),
            action="trial.labels_done",
            entity_type="trial",
            entity_id=trial.id,
            before={"labels_done_at": None},
            after={"labels_done_at": audit.format_time(trial.labels_done_at)},
        )
    return trial


def step_succeeded(session: Session, *, job: TuningJobRow) -> None:
    """A step's job succeeded: its set becomes the candidate; a spent budget ends the run.

    When the job proposed no set, the run keeps its candidate (the step's ``reason`` says
    why). A run that ended meanwhile records the step's set but keeps its candidate. The
    run is read under its lock (SQLite: the database's; PostgreSQL: its row ``FOR UPDATE``),
    the one an approval's or a stop's ending takes too, so an ending that commits first is
    seen here, and one that comes second waits and ends the run with this candidate: an
    ended run never gets a new candidate. The replaced candidate stays proposed
    (docs/personalization.md, "Earlier candidates").
    """
    step = step_of_job(session, job.id)
    if step is None:
        return
    run = lock_run(session, step.run_id)
    if run is None:
        return
    proposed = (job.result or {}).get("threshold_set") or {}
    if proposed.get("proposed"):
        step.threshold_set_id = int(proposed["id"])
        if run.status == "active":
            before = run_snapshot(run)
            run.candidate_set_id = step.threshold_set_id
            audit.record(
                session,
                actor="system",
                action="personalization_run.candidate",
                entity_type="personalization_run",
                entity_id=run.id,
                before=before,
                after=run_snapshot(run) | {"step": step.number},
            )
    if run.status == "active" and _budget_spent(session, run, step):
        end_run(session, run, reason="budget", actor="system")


def _budget_spent(
    session: Session, run: PersonalizationRunRow, step: PersonalizationStepRow
) -> bool:
    """True when every pair of a BO run has made ``budget_per_pair`` evaluations."""
    if run.method != "bo":
        return False
    spent = evaluations_of(session, step.job_id)
    return all(spent.get(p.value, 0) >= run.budget_per_pair for p in run_pairs(run))
