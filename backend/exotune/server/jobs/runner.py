"""The one job function: ``run_job(settings, job_id)`` runs a tuning job from its row."""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property, partial
from itertools import accumulate
from typing import Any, Protocol, TypedDict

from sqlalchemy import select, update
from sqlalchemy.orm import Session
from threadpoolctl import threadpool_limits

from ...core.trial import Trial
from ...core.tuning import (
    BoProgress,
    MultiPairResult,
    Observation,
    PairProgressCallback,
    TuningError,
    TuningResult,
    grid_axis,
    tune,
    tune_pairs,
)
from ...core.types import Pair, ThresholdSet
from ..db.base import utcnow
from ..db.engine import make_engine, session_factory, transaction
from ..db.models import BoObservationRow, SubjectRow, TuningJobRow
from ..serialization import jsonable
from ..services import audit, personalization
from ..services.jobs import (
    ALL_PAIRS,
    JobTrials,
    job_pairs,
    job_trials,
    observations,
    requeue,
    snapshot,
)
from ..services.personalization_steps import Continuation, continuation, step_of_job
from ..services.set_verdicts import verdict_metrics, without_verdict_word
from ..services.threshold_sets import add_proposed, base_thresholds
from ..settings import Settings

log = logging.getLogger(__name__)
SHUTDOWN_REASON = "the server shut down while the job was running; it resumes at the next start"


class StopFlag(Protocol):
    """Set when the queue shuts down (a ``threading.Event`` or a ``multiprocessing`` one)."""

    def is_set(self) -> bool:
        """True once the queue asked its jobs to stop."""
        ...

    def set(self) -> None:
        """Ask the jobs to stop."""
        ...


def _claim(session: Session, job_id: int) -> bool:
    """Move the job from queued to running (False: cancelled or taken meanwhile)."""
    now = utcnow()
    claimed = session.execute(
        update(TuningJobRow)
        .where(TuningJobRow.id == job_id, TuningJobRow.status == "queued")
        .values(status="running", started_at=now, heartbeat_at=now, error=None)
    )
    return bool(getattr(claimed, "rowcount", 0))


def _finish(session: Session, job: TuningJobRow, status: str, **values: Any) -> None:
    before = snapshot(job)
    job.status, job.finished_at = status, utcnow()
    for name, value in values.items():
        setattr(job, name, value)
    session.flush()
    audit.record(
        session,
        actor="system",
        action=f"tuning_job.{status}",
        entity_type="tuning_job",
        entity_id=job.id,
        before=before,
        after=snapshot(job),
    )


def _overall(report: dict[str, Any]) -> float | None:
    value = report.get("overall", {}).get("accuracy")
    return None if value is None else float(value)


def fail_if_running(session: Session, job_id: int, reason: str) -> str:
    """Fail a job that is still ``running`` with ``reason``; return its status afterwards."""
    job = session.get_one(TuningJobRow, job_id)
    if job.status == "running":
        _finish(session, job, "failed", error=reason)
    return job.status


@contextmanager
def _heartbeat(sessions: Any, job_id: int, every_s: float) -> Iterator[None]:
    """Stamp the job's heartbeat every ``every_s`` while the block runs.

    A thread of its own, so that a long evaluation (a large grid, a long trial)
    cannot look like a dead job to the sweep that re-queues stale ones.
    """
    done = threading.Event()

    def beat() -> None:
        while not done.wait(every_s):
            try:
                with transaction(sessions) as session:
                    session.execute(
                        update(TuningJobRow)
                        .where(TuningJobRow.id == job_id, TuningJobRow.status == "running")
                        .values(heartbeat_at=utcnow())
                    )
            except Exception:  # a missed beat is logged; the next one may succeed
                log.warning("heartbeat of tuning job %s failed", job_id, exc_info=True)

    thread = threading.Thread(target=beat, name=f"exotune-job-{job_id}-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()


def run_job(settings: Settings, job_id: int, stopping: StopFlag | None = None) -> None:
    """Run the job ``job_id``: load its trials, tune, store progress and the result."""
    engine = make_engine(settings)
    sessions = session_factory(engine)
    try:
        with transaction(sessions) as session:
            if not _claim(session, job_id):
                return
        with _heartbeat(sessions, job_id, settings.job_heartbeat_s):
            _run(sessions, job_id, stopping or threading.Event())
    except Exception:  # a bug must not leave the job running: record it, then log it
        log.exception("tuning job %s crashed", job_id)
        with transaction(sessions) as session:
            fail_if_running(session, job_id, "internal error while tuning; see server log")
    finally:
        engine.dispose()


@dataclass(frozen=True)
class _Plan:
    """What a run of the job needs, read from its row and the database before tuning."""

    method: str
    pairs: list[Pair]  # one pair, or all three for a job of pair "all", in order
    every_pair: bool  # pair "all": tuned one after another (tune_pairs), progress per pair
    chosen: JobTrials
    base: ThresholdSet
    iterations: int
    seed: int
    histories: dict[Pair, list[Observation]]  # BO: the stored evaluations of a resumed run
    # A personalization run's step: earlier points to continue from, evaluations per pair.
    continued: Continuation

    @cached_property
    def totals(self) -> dict[Pair, int]:
        """Evaluations each pair makes: BO ``iterations``, GSA its grid (SBA none)."""
        if self.method == "gsa":
            return {p: len(grid_axis(p)) ** 2 for p in self.pairs}
        if self.method != "bo":
            return dict.fromkeys(self.pairs, 0)
        return {p: self.continued.iterations.get(p, self.iterations) for p in self.pairs}

    @cached_property
    def offsets(self) -> dict[Pair, int]:
        """The job-wide iteration each pair's first evaluation follows."""
        return dict(zip(self.pairs, accumulate([0, *self.totals.values()]), strict=False))


def _run(sessions: Any, job_id: int, stopping: StopFlag) -> None:
    """Plan the claimed job, tune with progress, stop requests and resume, store the outcome."""
    plan = _plan(sessions, job_id)
    if plan is None:
        return
    should_stop = partial(_should_stop, sessions, job_id, stopping)
    on_iteration = partial(_store_progress, sessions, job_id, plan)
    try:
        result = _tune(plan, on_iteration, should_stop)
    except TuningError as exc:
        with transaction(sessions) as session:
            if (job := _still_ours(session, job_id)) is not None:
                _finish(session, job, "failed", error=f"Tuning cannot run: {exc}.")
        return
    with transaction(sessions) as session:
        if (job := _still_ours(session, job_id)) is not None:
            _conclude(session, job, result, shutting_down=stopping.is_set())
            if job.status == "succeeded":  # a personalization step: its candidate, its budget
                personalization.step_succeeded(session, job=job)


def _plan(sessions: Any, job_id: int) -> _Plan | None:
    """Read the job's trials and thresholds, and its history to resume (None: it failed)."""
    with transaction(sessions) as session:
        job = session.get_one(TuningJobRow, job_id)
        pairs = job_pairs(job)
        histories = _resume_or_restart(session, job, pairs)
        subject = session.get_one(SubjectRow, job.subject_id)
        base = base_thresholds(session, subject=subject)
        try:
            chosen = job_trials(session, job=job)
        except TuningError as exc:  # a chosen trial lost its labels or a chunk since
            _finish(session, job, "failed", error=f"Tuning cannot run: {exc}.")
            return None
        job.label_revisions = chosen.label_revisions
        job.label_fingerprints = chosen.label_fingerprints
        step = step_of_job(session, job.id)
        return _Plan(
            method=job.method,
            pairs=pairs,
            every_pair=job.pair == ALL_PAIRS,
            chosen=chosen,
            base=base,
            iterations=int(job.params.get("iterations", 30)),
            seed=int(job.params.get("seed", 0)),
            histories=histories,
            continued=continuation(session, step=step) if step is not None else Continuation(),
        )


def _resume_or_restart(
    session: Session, job: TuningJobRow, pairs: list[Pair]
) -> dict[Pair, list[Observation]]:
    """BO: the stored evaluations per pair, to replay. GSA, SBA: none (the stored deleted)."""
    stored = observations(session, job_id=job.id)
    histories: dict[Pair, list[Observation]] = {}
    if stored and job.method == "bo":
        # Interrupted BO run: replay its stored evaluations (per pair) and continue.
        for o in stored:
            pair = Pair.parse(o.pair) if o.pair else pairs[0]
            histories.setdefault(pair, []).append(Observation((o.x[0], o.x[1]), o.y, o.source))
    else:
        # GSA and SBA are cheap and deterministic: run them again from the start.
        for row in stored:
            session.delete(row)
    return histories


class _Shared(TypedDict):
    """The arguments that ``tune`` and ``tune_pairs`` take alike."""

    train: list[Trial] | None
    eval: list[Trial] | None
    iterations: int
    seed: int
    should_stop: Callable[[], bool]


def _tune(
    plan: _Plan, on_iteration: PairProgressCallback, should_stop: Callable[[], bool]
) -> TuningResult | MultiPairResult:
    """Tune the plan's pairs: one pair with ``tune``, every pair in order with ``tune_pairs``."""
    chosen = plan.chosen
    shared = _Shared(
        train=chosen.train,
        eval=chosen.eval,
        iterations=plan.iterations,
        seed=plan.seed,
        should_stop=should_stop,
    )
    with threadpool_limits(1, "blas"):
        if plan.every_pair:
            return tune_pairs(
                plan.method,
                plan.pairs,
                chosen.trials,
                plan.base,
                on_iteration=on_iteration,
                histories=plan.histories,
                earlier=plan.continued.earlier,
                iterations_by_pair=plan.continued.iterations,
                **shared,
            )
        (pair,) = plan.pairs
        shared["iterations"] = plan.continued.iterations.get(pair, plan.iterations)
        return tune(
            plan.method,
            pair,
            chosen.trials,
            plan.base,
            on_iteration=partial(on_iteration, pair),
            history=plan.histories.get(pair, []),
            earlier=plan.continued.earlier.get(pair, []),
            **shared,
        )


def _should_stop(sessions: Any, job_id: int, stopping: StopFlag) -> bool:
    """True once the queue shuts down, the job is cancelled, or another run took it over."""
    if stopping.is_set():
        return True
    with transaction(sessions) as session:
        status, cancel = session.execute(
            select(TuningJobRow.status, TuningJobRow.cancel_requested).where(
                TuningJobRow.id == job_id
            )
        ).one()
        # Not running any more: the sweep took this run for dead and re-queued the job.
        return bool(cancel) or status != "running"


def _store_progress(
    sessions: Any, job_id: int, plan: _Plan, pair: Pair, progress: BoProgress
) -> None:
    """Store one evaluation and the job's progress (iterations count across the pairs)."""
    offset = plan.offsets[pair]
    shown: dict[str, Any] = {"iteration": offset + progress.iteration}
    if plan.every_pair:
        shown |= {
            "total": sum(plan.totals.values()),
            "pair": pair.value,
            "pair_iteration": progress.iteration,
            "pair_total": progress.total,
        }
    else:
        shown["total"] = progress.total
    with transaction(sessions) as session:
        session.add(
            BoObservationRow(
                job_id=job_id,
                iteration=offset + progress.iteration,  # unique across the pairs
                x=[float(v) for v in progress.thresholds_tried],
                y=float(progress.j),
                source=progress.source,
                pair=pair.value,
            )
        )
        job = session.get_one(TuningJobRow, job_id)
        job.progress = jsonable(
            shown
            | {
                "j": progress.j,
                "best_j": progress.best_j,
                "best_thresholds": list(progress.best_thresholds),
            }
        )
        job.heartbeat_at = utcnow()


def _still_ours(session: Session, job_id: int) -> TuningJobRow | None:
    """The job, unless the sweep re-queued it while this run went on (then its outcome drops)."""
    job = session.get_one(TuningJobRow, job_id)
    if job.status != "running":
        log.warning("tuning job %s was re-queued while this run went on; result dropped", job_id)
        return None
    return job


def _conclude(
    session: Session,
    job: TuningJobRow,
    result: TuningResult | MultiPairResult,
    *,
    shutting_down: bool,
) -> None:
    """Store the result: re-queued (shut down), cancelled, or succeeded with a proposed set.

    A result that changes no threshold (its proof says ``changed`` False) succeeds but
    proposes no set: there would be nothing to sign. ``threshold_set`` in the stored result
    says which set the job proposed, or why none.
    """
    document = jsonable(result.to_dict())
    if shutting_down and not job.cancel_requested:
        # Shut down mid-run: back to the queue; the next start resumes from history.
        requeue(session, job, reason=SHUTDOWN_REASON)
    elif job.cancel_requested:
        cancelled = _no_set("the job was cancelled.")
        _finish(session, job, "cancelled", result=document | cancelled)
    elif document["proof"] is not None and not document["proof"]["changed"]:
        unchanged = _no_set(without_verdict_word(document["proof"]["reason"]))
        _finish(session, job, "succeeded", result=document | unchanged)
    else:
        _finish(session, job, "succeeded", result=document)
        subject = session.get_one(SubjectRow, job.subject_id)
        row = add_proposed(
            session,
            subject=subject,
            thresholds=result.thresholds,
            source_method=job.method,
            actor="system",
            tuning_job_id=job.id,
            metrics=_metrics(document),
        )
        offered = None if document["proof"] is None else bool(document["proof"]["offered"])
        proposed = {"proposed": True, "id": row.id, "version": row.version, "offered": offered}
        job.result = document | {"threshold_set": proposed}


def _no_set(why: str) -> dict[str, Any]:
    """The ``threshold_set`` entry of a result that proposes no set, and why."""
    return {"threshold_set": {"proposed": False, "message": f"No threshold set proposed: {why}"}}


def _metrics(document: dict[str, Any]) -> dict[str, Any]:
    """What the proposed set records of the job's result (one pair or several)."""
    metrics = {
        "before_overall_accuracy": _overall(document["before"]),
        "after_overall_accuracy": _overall(document["after"]),
        "best_j": document["best_j"],
        "evaluations": document["evaluations"],
    }
    if "results" in document:  # several pairs: J per pair, the pairs that ran
        metrics |= {"best_j_by_pair": document["best_j_by_pair"], "pairs": document["ran"]}
    if document["proof"] is not None:
        metrics |= verdict_metrics(document["proof"])
    return metrics
