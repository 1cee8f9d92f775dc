"""Tuning jobs: create (validated up front), show (with trace and staleness), cancel, recover.

The database is the job's state; :func:`exotune.server.jobs.runner.run_job` does the work.
"""

from __future__ import annotations

import hashlib
from collections import defaultdict
from collections.abc import Collection, Iterable
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from ...core.trial import Trial
from ...core.tuning import METHODS, TuningError
from ...core.types import Pair
from ..db.base import utcnow
from ..db.models import (
    JOB_STATUSES,
    BoObservationRow,
    LabelRow,
    SubjectRow,
    TrialRow,
    TuningJobRow,
    UserRow,
)
from ..errors import ConflictError, InvalidInputError
from ..schemas.jobs import TuningJobCreate
from . import audit
from .common import get_or_404
from .evaluation import subject_trials
from .subjects import get_subject
from .threshold_sets import base_thresholds, emails_of
from .trial_rows import trials_missing_chunks, trials_of_subject

FINISHED = ("succeeded", "failed", "cancelled")
#: The ``pair`` of a job that tunes every pair, one after another (``tune_pairs``).
ALL_PAIRS = "all"
RESTART_REASON = (
    "the server restarted while the job was running; the job was queued again and resumes "
    "from its stored evaluations"
)


def snapshot(job: TuningJobRow) -> dict[str, Any]:
    """What the audit log records of a job."""
    return {
        "subject_id": job.subject_id,
        "method": job.method,
        "pair": job.pair,
        "params": job.params,
        "status": job.status,
        "error": job.error,
    }


def _subject_trial_ids(session: Session, subject_id: int) -> set[int]:
    query = trials_of_subject(subject_id).with_only_columns(TrialRow.id)
    return set(session.scalars(query))


def _labelled(session: Session, trial_ids: set[int]) -> set[int]:
    if not trial_ids:
        return set()
    query = (
        select(LabelRow.trial_id)
        .where(LabelRow.trial_id.in_(trial_ids), LabelRow.deleted_at.is_(None))
        .distinct()
    )
    return set(session.scalars(query))


def create_job(
    session: Session,
    *,
    subject_id: int,
    job_in: TuningJobCreate,
    user: UserRow,
    actor: str | None = None,
    extra_params: dict[str, Any] | None = None,
) -> TuningJobRow:
    """Validate a tuning request and store it as a queued job (the caller submits it).

    ``actor``: who the audit names (default the user; ``system`` for a personalization
    run's step, started by the run). ``extra_params`` go into the job's params as well.
    """
    subject = get_subject(session, subject_id=subject_id)
    method = job_in.method.strip().lower()
    if method not in METHODS:
        raise InvalidInputError(
            f"Unknown tuning method {job_in.method!r}; use one of {list(METHODS)}."
        )
    pair = _parse_pair(job_in.pair)
    base_thresholds(session, subject=subject)  # 422 now, not in the worker, if there is none
    own = _subject_trial_ids(session, subject.id)
    chosen = set(job_in.train_trial_ids or []) | set(job_in.eval_trial_ids or [])
    foreign = sorted(chosen - own)
    if foreign:
        raise InvalidInputError(
            f"Trials {foreign} are not trials of subject {subject.code}; "
            "tune on the subject's own trials."
        )
    both = sorted(set(job_in.train_trial_ids or []) & set(job_in.eval_trial_ids or []))
    if both:
        raise InvalidInputError(
            f"Trials {both} are both training and evaluation trials; "
            "evaluating on training data would overstate the accuracy."
        )
    labelled = _labelled(session, chosen or own)
    unlabelled = sorted(chosen - labelled)
    if unlabelled:
        raise InvalidInputError(f"Trials {unlabelled} have no labels: label them before tuning.")
    if not labelled:
        raise InvalidInputError(
            f"Subject {subject.code} has no labelled trials: import or label trials first."
        )
    gappy = trials_missing_chunks(session, labelled)
    if chosen & gappy:
        raise InvalidInputError(
            f"Trials {sorted(chosen & gappy)} are missing chunks: tuning needs every chunk "
            "(the trial page lists the missing ones; tune once the device has sent them)."
        )
    if not labelled - gappy:
        raise InvalidInputError(
            f"Every labelled trial of subject {subject.code} is missing chunks: tuning needs "
            "a trial with every chunk."
        )
    job = TuningJobRow(
        subject_id=subject.id,
        method=method,
        pair=pair,
        params=job_in.model_dump(exclude={"method", "pair"}) | (extra_params or {}),
        status="queued",
        progress={},
        created_by=user.id,
    )
    session.add(job)
    session.flush()
    audit.record(
        session,
        actor=actor or audit.actor_of(user=user),
        action="tuning_job.created",
        entity_type="tuning_job",
        entity_id=job.id,
        after=snapshot(job),
    )
    return job


def _parse_pair(text: str) -> str:
    """The stored spelling of a requested pair: a ``Pair`` value, or ``"all"``."""
    if text.strip().lower() == ALL_PAIRS:
        return ALL_PAIRS
    try:
        return Pair.parse(text).value
    except ValueError:
        options = [p.value for p in Pair] + [ALL_PAIRS]
        raise InvalidInputError(
            f"Unknown pair {text!r}; use one of {options} ({ALL_PAIRS!r} tunes the three "
            "one after another)."
        ) from None


def job_pairs(job: TuningJobRow) -> list[Pair]:
    """The pairs a job tunes, in order (all three for a job of pair ``"all"``).

    A personalization run's step over two pairs has pair ``"all"`` and names them in
    ``params["pairs"]`` (the column holds one pair's name or ``"all"``).
    """
    if job.pair == ALL_PAIRS and job.params.get("pairs"):
        return [Pair.parse(p) for p in job.params["pairs"]]
    return list(Pair) if job.pair == ALL_PAIRS else [Pair.parse(job.pair)]


def get_job(session: Session, *, job_id: int) -> TuningJobRow:
    """The job with this id, or 404."""
    return get_or_404(session, TuningJobRow, job_id, "tuning job")


def observations(session: Session, *, job_id: int) -> list[BoObservationRow]:
    """The job's stored observations, in iteration order."""
    return list(
        session.scalars(
            select(BoObservationRow)
            .where(BoObservationRow.job_id == job_id)
            .order_by(BoObservationRow.iteration)
        )
    )


@dataclass(frozen=True)
class JobTrials:
    """A job's trials as the tuner takes them: all, training and evaluation (None: not chosen)."""

    trials: list[Trial]
    train: list[Trial] | None
    eval: list[Trial] | None
    label_revisions: dict[str, int]  # trial id → the label revision read, for ``is_stale``
    label_fingerprints: dict[str, str]  # trial id → its labels as read (``label_fingerprints``)


def job_trials(session: Session, *, job: TuningJobRow) -> JobTrials:
    """Load the job's labelled trials; a TuningError names a chosen trial that cannot be used
    now (its labels were deleted, or a later chunk came before an earlier one)."""
    subject = session.get_one(SubjectRow, job.subject_id)
    train_ids = job.params.get("train_trial_ids") or []
    eval_ids = job.params.get("eval_trial_ids") or []
    loaded = subject_trials(session, subject=subject, trial_ids=(train_ids + eval_ids) or None)
    by_id = {row.id: core for row, core in loaded}
    gone = [i for i in train_ids + eval_ids if i not in by_id]
    if gone:
        why = (
            "is missing chunks now"
            if trials_missing_chunks(session, gone[:1])
            else "has no labels or samples any more"
        )
        raise TuningError(f"trial {gone[0]} of the job {why}")
    return JobTrials(
        trials=[core for _, core in loaded],
        train=[by_id[i] for i in train_ids] or None,
        eval=[by_id[i] for i in eval_ids] or None,
        label_revisions={str(row.id): row.label_revision for row, _ in loaded},
        label_fingerprints=label_fingerprints(session, [row.id for row, _ in loaded]),
    )


#: Label times are compared to the microsecond: a nudge and its undo land on the same time.
FINGERPRINT_DECIMALS = 6


def label_fingerprints(session: Session, trial_ids: Collection[int]) -> dict[str, str]:
    """Per trial: a SHA-256 of its active labels (corrected time to the microsecond, mode).

    Two fingerprints are equal exactly when the trial's labels say the same modes from the same
    times, whatever edits happened between (moved and moved back, deleted and added again).
    """
    if not trial_ids:
        return {}
    rows = session.execute(
        select(LabelRow.trial_id, LabelRow.t_s, LabelRow.mode)
        .where(LabelRow.trial_id.in_(list(trial_ids)), LabelRow.deleted_at.is_(None))
        .order_by(LabelRow.trial_id, LabelRow.t_s, LabelRow.id)
    )
    labels: dict[int, list[str]] = defaultdict(list)
    for trial_id, t_s, mode in rows:
        labels[trial_id].append(
            f"{round(t_s, FINGERPRINT_DECIMALS):.{FINGERPRINT_DECIMALS}f}:{mode}"
        )
    return {
        str(i): hashlib.sha256(";".join(labels.get(i, [])).encode()).hexdigest() for i in trial_ids
    }


def _stale_jobs(session: Session, jobs: Iterable[TuningJobRow]) -> dict[int, bool]:
    """Per job: True when the labels of a trial it used differ from those it read.

    A trial whose label revision is unchanged is as the job read it; for one whose revision
    moved, its labels' fingerprint decides (a job without fingerprints, from before migration
    0014, is stale on any revision change). Two queries for any number of jobs.
    """
    jobs = list(jobs)
    ids = {int(key) for job in jobs for key in (job.label_revisions or {})}
    now: dict[int, int] = {}
    if ids:
        now = dict(
            session.execute(
                select(TrialRow.id, TrialRow.label_revision).where(TrialRow.id.in_(ids))
            ).all()
        )
    moved = {
        job.id: [k for k, rev in (job.label_revisions or {}).items() if now.get(int(k)) != rev]
        for job in jobs
    }
    checkable = {
        int(k)
        for job in jobs
        if job.label_fingerprints
        for k in moved[job.id]
        if int(k) in now and k in job.label_fingerprints
    }
    current = label_fingerprints(session, checkable)
    return {
        job.id: any(
            not job.label_fingerprints
            or current.get(k) is None
            or current[k] != job.label_fingerprints.get(k)
            for k in moved[job.id]
        )
        for job in jobs
    }


def is_stale(session: Session, *, job: TuningJobRow) -> bool:
    """True when the labels of a trial the job used differ from those it read."""
    return _stale_jobs(session, [job])[job.id]


def job_view(session: Session, *, job_id: int) -> dict[str, Any]:
    """A job as the API shows it: status, progress, trace so far, result, error, stale."""
    job = get_job(session, job_id=job_id)
    trace = []
    best: dict[str | None, float] = {}  # per pair: J of different pairs do not compare
    for obs in observations(session, job_id=job.id):
        best[obs.pair] = min(best.get(obs.pair, float("inf")), obs.y)
        trace.append(
            {
                "iteration": obs.iteration,
                "pair": obs.pair or job.pair,
                "thresholds": obs.x,
                "j": obs.y,
                "best_j": best[obs.pair],
                "source": obs.source,
            }
        )
    emails = emails_of(session, [job.created_by])
    code = session.scalar(select(SubjectRow.code).where(SubjectRow.id == job.subject_id))
    stale = is_stale(session, job=job)
    return _view(job, trace=trace, stale=stale, emails=emails, subject_code=code)


def _view(
    job: TuningJobRow,
    *,
    trace: list[dict[str, Any]],
    stale: bool,
    emails: dict[int, str],
    subject_code: str | None,
) -> dict[str, Any]:
    """The fields of ``TuningJobOut``; ``emails`` maps user ids to their emails."""
    return {
        "id": job.id,
        "subject_id": job.subject_id,
        "subject_code": subject_code,
        "method": job.method,
        "pair": job.pair,
        "params": job.params,
        "status": job.status,
        "progress": job.progress,
        "trace": trace,
        "result": job.result,
        "error": job.error,
        "label_revisions": job.label_revisions,
        "stale": stale,
        "cancel_requested": job.cancel_requested,
        "created_by": job.created_by,
        "created_by_email": emails.get(job.created_by) if job.created_by is not None else None,
        "created_at": job.created_at,
        "started_at": job.started_at,
        "heartbeat_at": job.heartbeat_at,
        "finished_at": job.finished_at,
    }


def list_jobs(
    session: Session,
    *,
    subject_id: int | None = None,
    method: str | None = None,
    status: str | None = None,
    limit: int = 100,
    offset: int = 0,
) -> list[dict[str, Any]]:
    """Jobs newest first (a subject's, or every subject's), as the API shows them but without
    their trace; ``method`` and ``status`` narrow them. A fixed number of queries per page."""
    query = select(TuningJobRow, SubjectRow.code).join(
        SubjectRow, SubjectRow.id == TuningJobRow.subject_id
    )
    if subject_id is not None:
        get_subject(session, subject_id=subject_id)
        query = query.where(TuningJobRow.subject_id == subject_id)
    if method is not None:
        if method not in METHODS:
            raise InvalidInputError(f"Unknown method {method!r}; use one of {sorted(METHODS)}.")
        query = query.where(TuningJobRow.method == method)
    if status is not None:
        if status not in JOB_STATUSES:
            raise InvalidInputError(
                f"Unknown job status {status!r}; use one of {list(JOB_STATUSES)}."
            )
        query = query.where(TuningJobRow.status == status)
    rows = session.execute(
        query.order_by(TuningJobRow.created_at.desc(), TuningJobRow.id.desc())
        .limit(limit)
        .offset(offset)
    ).all()
    found = [job for job, _code in rows]
    codes = {job.id: code for job, code in rows}
    stale = _stale_jobs(session, found)
    emails = emails_of(session, [job.created_by for job in found])  # one query for all
    views = []
    for job in found:
        view = _view(job, trace=[], stale=stale[job.id], emails=emails, subject_code=codes[job.id])
        view["result"] = _without_traces(view["result"])
        views.append(view)
    return views


def _without_traces(result: dict[str, Any] | None) -> dict[str, Any] | None:
    """A job's result without the search traces in it (and in each pair's of an all-pairs job):
    a list shows what each job found; its trace is for the job's own page (a quarter of a
    result, 30 evaluations' thresholds and J)."""
    if result is None:
        return None
    kept = {key: value for key, value in result.items() if key != "trace"}
    if isinstance(kept.get("results"), list):
        kept["results"] = [
            _without_traces(part) if isinstance(part, dict) else part for part in kept["results"]
        ]
    return kept


def cancel_job(session: Session, *, job_id: int, user: UserRow) -> TuningJobRow:
    """Cancel a queued job now; ask a running one to stop after its current evaluation."""
    job = get_job(session, job_id=job_id)
    if job.status in FINISHED:
        raise ConflictError(
            f"Tuning job {job.id} is {job.status} already; there is nothing to cancel."
        )
    before = snapshot(job)
    # Conditional updates: the worker may move the job from queued to running meanwhile.
    done = session.execute(
        update(TuningJobRow)
        .where(TuningJobRow.id == job.id, TuningJobRow.status == "queued")
        .values(status="cancelled", finished_at=utcnow(), cancel_requested=True)
    )
    if not getattr(done, "rowcount", 0):
        session.execute(
            update(TuningJobRow).where(TuningJobRow.id == job.id).values(cancel_requested=True)
        )
    session.refresh(job)
    audit.record(
        session,
        actor=audit.actor_of(user=user),
        action="tuning_job.cancel_requested" if job.status == "running" else "tuning_job.cancelled",
        entity_type="tuning_job",
        entity_id=job.id,
        before=before,
        after=snapshot(job),
    )
    return job


def recover(session: Session, *, stale_s: float) -> tuple[list[int], list[int]]:
    """At start-up: re-queue running jobs whose heartbeat stopped; return (requeued, queued) ids."""
    cutoff = utcnow() - timedelta(seconds=stale_s)
    stale = list(
        session.scalars(
            select(TuningJobRow).where(
                TuningJobRow.status == "running",
                func.coalesce(
                    TuningJobRow.heartbeat_at, TuningJobRow.started_at, TuningJobRow.created_at
                )
                < cutoff,
            )
        )
    )
    for job in stale:
        requeue(session, job, reason=RESTART_REASON)
    queued = list(session.scalars(select(TuningJobRow.id).where(TuningJobRow.status == "queued")))
    return [job.id for job in stale], queued


def requeue(session: Session, job: TuningJobRow, *, reason: str) -> None:
    """Put an interrupted running job back in the queue (its observations are kept)."""
    before = snapshot(job)
    job.status, job.error = "queued", reason
    job.heartbeat_at = None
    audit.record(
        session,
        actor="system",
        action="tuning_job.requeued",
        entity_type="tuning_job",
        entity_id=job.id,
        before=before,
        after=snapshot(job),
    )
