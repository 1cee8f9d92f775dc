"""Steps of a personalization run: when one is due, its tuning job, its continuation, its end.

A step is due when the run's session holds a complete trial that the newest step did not
train on, and no step job is queued or running. Complete: stopped (or imported), labelled,
every chunk present, and either its labels are marked done or the trial stopped and its
labels last changed ``quiet_s`` ago or earlier. The step's job tunes on every labelled trial
of the subject (this session's complete ones, every other session's), in protocol order.

BO continues: the job's runner asks :func:`continuation` for each pair's earlier points (the
newest succeeded step's evaluated points, then the run's candidate) and how many evaluations
the pair makes (earlier + ``step_iterations``, capped by ``budget_per_pair``).
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ...core.tuning import earlier_points
from ...core.tuning.bo_state import Point
from ...core.types import Pair, ThresholdSet
from ..db.base import utcnow
from ..db.engine import begin_write
from ..db.models import (
    BoObservationRow,
    LabelEditRow,
    LabelRow,
    PersonalizationRunRow,
    PersonalizationStepRow,
    SampleChunkRow,
    ThresholdSetRow,
    TrialRow,
    TuningJobRow,
    UserRow,
)
from ..schemas.jobs import TuningJobCreate
from . import audit
from .jobs import ALL_PAIRS, create_job
from .personalization_end import BUSY, newest_step
from .trial_rows import trials_missing_chunks, trials_of_subject


def run_pairs(run: PersonalizationRunRow) -> list[Pair]:
    """The run's pairs, in the order they are tuned."""
    return [Pair.parse(p) for p in run.pairs]


def busy_job(session: Session, step: PersonalizationStepRow | None) -> TuningJobRow | None:
    """The step's job while it is queued or running."""
    if step is None or step.job_id is None:
        return None
    job = session.get(TuningJobRow, step.job_id)
    return job if job is not None and job.status in BUSY else None


def _usable(session: Session, trials: Sequence[TrialRow]) -> list[TrialRow]:
    """The trials that are not recording, have a label, and every chunk (at least one)."""
    ids = [t.id for t in trials if t.status != "recording"]
    if not ids:
        return []
    labelled = set(
        session.scalars(
            select(LabelRow.trial_id)
            .where(LabelRow.trial_id.in_(ids), LabelRow.deleted_at.is_(None))
            .distinct()
        )
    )
    with_chunks = set(
        session.scalars(
            select(SampleChunkRow.trial_id).where(SampleChunkRow.trial_id.in_(ids)).distinct()
        )
    )
    ok = (labelled & with_chunks) - trials_missing_chunks(session, ids)
    return [t for t in trials if t.id in ok]


def _last_label_change(session: Session, trial_ids: Collection[int]) -> dict[int, datetime]:
    """Trial id → when one of its labels was last created, moved or deleted."""
    if not trial_ids:
        return {}
    rows = session.execute(
        select(LabelRow.trial_id, func.max(LabelEditRow.at))
        .join(LabelEditRow, LabelEditRow.label_id == LabelRow.id)
        .where(LabelRow.trial_id.in_(list(trial_ids)))
        .group_by(LabelRow.trial_id)
    ).all()
    return {int(trial_id): at for trial_id, at in rows}


def complete_trials(
    session: Session, run: PersonalizationRunRow, *, now: datetime | None = None
) -> list[int]:
    """The ids of the run's session's complete trials, in protocol order (module docstring)."""
    cutoff = (now or utcnow()) - timedelta(seconds=run.quiet_s)
    trials = list(
        session.scalars(
            select(TrialRow).where(TrialRow.session_id == run.session_id).order_by(TrialRow.id)
        )
    )
    usable = _usable(session, trials)
    changed = _last_label_change(session, [t.id for t in usable])
    out = []
    for trial in usable:
        stopped = trial.stopped_at or trial.started_at
        quiet = stopped <= cutoff and changed.get(trial.id, stopped) <= cutoff
        if trial.labels_done_at is not None or quiet:
            out.append(trial.id)
    return out


def training_trials(session: Session, run: PersonalizationRunRow, complete: list[int]) -> list[int]:
    """Every labelled trial of the subject a step trains on: this session's complete ones
    and the usable ones of its other sessions, in protocol (id) order."""
    trials = list(session.scalars(trials_of_subject(run.subject_id)))
    done = set(complete)
    return [
        t.id for t in _usable(session, trials) if t.session_id != run.session_id or t.id in done
    ]


def active_run_ids(session: Session) -> list[int]:
    """The ids of every active run."""
    return list(
        session.scalars(
            select(PersonalizationRunRow.id)
            .where(PersonalizationRunRow.status == "active")
            .order_by(PersonalizationRunRow.id)
        )
    )


def lock_run(session: Session, run_id: int) -> PersonalizationRunRow | None:
    """The run, under the write lock that serializes its steps and their candidates (SQLite: the
    database's; PostgreSQL: its row)."""
    if begin_write(session):
        return session.get(PersonalizationRunRow, run_id, populate_existing=True)
    return session.get(PersonalizationRunRow, run_id, with_for_update=True, populate_existing=True)


def _due(session: Session, run: PersonalizationRunRow | None) -> list[int] | None:
    """The session's complete trials when the run's next step is due, else None."""
    if run is None or run.status != "active":
        return None
    newest = newest_step(session, run.id)
    if busy_job(session, newest) is not None:
        return None
    complete = complete_trials(session, run)
    trained = set(newest.trial_ids) if newest is not None else set()
    return complete if set(complete) - trained else None


def step_if_due(session: Session, *, run_id: int) -> TuningJobRow | None:
    """Create the run's next step and its queued job when one is due; None when not.

    Decided twice: first without a lock (most sweeps find nothing to do and take no write
    lock), then again under the run's lock, which serializes two sweeps at once (two server
    processes); the unique (run_id, number) of the steps refuses a second step of one
    number whatever happens.
    """
    if _due(session, session.get(PersonalizationRunRow, run_id)) is None:
        return None
    session.rollback()  # end the read, so that the lock's transaction sees the newest commit
    run = lock_run(session, run_id)
    complete = _due(session, run)
    if run is None or complete is None:
        return None
    return queue_step(session, run, training_trials(session, run, complete))


def queue_step(session: Session, run: PersonalizationRunRow, trial_ids: list[int]) -> TuningJobRow:
    """Add the run's next step over ``trial_ids`` and its queued job (the caller submits it).

    The sweep calls it under the run's lock; ``serve --demo`` seeds its finished run with it.
    """
    newest = newest_step(session, run.id)
    number = (newest.number if newest is not None else 0) + 1
    job = _step_job(session, run, trial_ids, number)
    step = PersonalizationStepRow(
        run_id=run.id,
        number=number,
        job_id=job.id,
        trial_ids=trial_ids,
        label_revisions={
            str(i): r
            for i, r in session.execute(
                select(TrialRow.id, TrialRow.label_revision).where(TrialRow.id.in_(trial_ids))
            ).all()
        },
    )
    session.add(step)
    session.flush()  # IntegrityError when another process made this step first
    audit.record(
        session,
        actor="system",
        action="personalization_run.step_queued",
        entity_type="personalization_run",
        entity_id=run.id,
        after={"step": number, "job_id": job.id, "trial_ids": trial_ids},
    )
    return job


def _step_job(
    session: Session, run: PersonalizationRunRow, trial_ids: list[int], number: int
) -> TuningJobRow:
    """The step's tuning job: every pair of the run in one job (pair "all" for several)."""
    pairs = run_pairs(run)
    user = session.get_one(UserRow, run.created_by)
    job_in = TuningJobCreate(
        method=run.method,
        pair=pairs[0].value if len(pairs) == 1 else ALL_PAIRS,
        train_trial_ids=trial_ids,
        iterations=run.step_iterations,
    )
    extra: dict[str, Any] = {"personalization": {"run_id": run.id, "step": number}}
    if len(pairs) > 1:
        extra["pairs"] = [p.value for p in pairs]
    return create_job(
        session,
        subject_id=run.subject_id,
        job_in=job_in,
        user=user,
        actor="system",
        extra_params=extra,
    )


def step_of_job(session: Session, job_id: int) -> PersonalizationStepRow | None:
    """The step whose tuning job this is (None: an ordinary job)."""
    return session.scalar(
        select(PersonalizationStepRow).where(PersonalizationStepRow.job_id == job_id)
    )


def previous_succeeded(
    session: Session, step: PersonalizationStepRow
) -> PersonalizationStepRow | None:
    """The newest earlier step of the run whose job succeeded."""
    return session.scalar(
        select(PersonalizationStepRow)
        .join(TuningJobRow, TuningJobRow.id == PersonalizationStepRow.job_id)
        .where(
            PersonalizationStepRow.run_id == step.run_id,
            PersonalizationStepRow.number < step.number,
            TuningJobRow.status == "succeeded",
        )
        .order_by(PersonalizationStepRow.number.desc())
        .limit(1)
    )


def points_by_pair(session: Session, job_id: int, pairs: Sequence[Pair]) -> dict[Pair, list[Point]]:
    """A job's evaluated points per pair, in iteration order."""
    out: dict[Pair, list[Point]] = {p: [] for p in pairs}
    rows = session.scalars(
        select(BoObservationRow)
        .where(BoObservationRow.job_id == job_id)
        .order_by(BoObservationRow.iteration)
    )
    for row in rows:
        pair = Pair.parse(row.pair) if row.pair else pairs[0]
        out.setdefault(pair, []).append((float(row.x[0]), float(row.x[1])))
    return out


@dataclass(frozen=True)
class Continuation:
    """How a step's BO goes on: earlier points and total evaluations per pair."""

    earlier: dict[Pair, list[Point]] = field(default_factory=dict)
    iterations: dict[Pair, int] = field(default_factory=dict)


def continuation(session: Session, *, step: PersonalizationStepRow) -> Continuation:
    """Each pair's earlier points (the newest succeeded step's, then the candidate's) and its
    evaluations: the earlier ones plus ``step_iterations``, at most ``budget_per_pair``."""
    run = session.get_one(PersonalizationRunRow, step.run_id)
    if run.method != "bo":
        return Continuation()
    pairs = run_pairs(run)
    previous = previous_succeeded(session, step)
    points = (
        points_by_pair(session, previous.job_id, pairs)
        if previous is not None and previous.job_id is not None
        else {}
    )
    candidate = _candidate_thresholds(session, run) if previous is not None else None
    earlier: dict[Pair, list[Point]] = {}
    iterations: dict[Pair, int] = {}
    for pair in pairs:
        go, back = pair.transitions
        at = (candidate[go], candidate[back]) if candidate is not None else None
        earlier[pair] = earlier_points(points.get(pair, []), at)
        spent = len(earlier[pair])
        iterations[pair] = spent + max(0, min(run.step_iterations, run.budget_per_pair - spent))
    return Continuation(earlier, iterations)


def _candidate_thresholds(session: Session, run: PersonalizationRunRow) -> ThresholdSet | None:
    if run.candidate_set_id is None:
        return None
    row = session.get_one(ThresholdSetRow, run.candidate_set_id)
    return ThresholdSet.from_dict(row.document)


def evaluations_of(session: Session, job_id: int | None) -> dict[str, int]:
    """Pair → the job's stored evaluations (its BO history)."""
    if job_id is None:
        return {}
    rows = session.execute(
        select(BoObservationRow.pair, func.count())
        .where(BoObservationRow.job_id == job_id)
        .group_by(BoObservationRow.pair)
    ).all()
    return {str(pair): int(n) for pair, n in rows if pair is not None}
