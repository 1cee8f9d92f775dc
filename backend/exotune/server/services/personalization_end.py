"""How a personalization run ends: the one writer of its status, with an audited reason.

A run ends on the clinician's stop, on the approval of any set of its subject
(services/approvals.py), when its session ends (services/sessions.py), or when its BO budget
is spent (the runner, after a step). Ending cancels the step job still queued or running
(not after the budget: that step has just finished). Imports no other service but the
audit, so the services that end runs import it without a cycle.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session

from ..db.base import utcnow
from ..db.models import PersonalizationRunRow, PersonalizationStepRow, TuningJobRow
from . import audit

END_REASONS = ("approved", "stopped", "budget", "session_ended")
#: Job statuses during which a run waits for its step to finish.
BUSY = ("queued", "running")


def run_snapshot(run: PersonalizationRunRow) -> dict[str, Any]:
    """What the audit log records of a run."""
    return {
        "session_id": run.session_id,
        "subject_id": run.subject_id,
        "method": run.method,
        "pairs": list(run.pairs),
        "budget_per_pair": run.budget_per_pair,
        "step_iterations": run.step_iterations,
        "quiet_s": run.quiet_s,
        "status": run.status,
        "end_reason": run.end_reason,
        "candidate_set_id": run.candidate_set_id,
    }


def newest_step(session: Session, run_id: int) -> PersonalizationStepRow | None:
    """The run's step with the highest number."""
    return session.scalar(
        select(PersonalizationStepRow)
        .where(PersonalizationStepRow.run_id == run_id)
        .order_by(PersonalizationStepRow.number.desc())
        .limit(1)
    )


def _job_snapshot(job: TuningJobRow) -> dict[str, Any]:
    return {"status": job.status, "cancel_requested": job.cancel_requested}


def end_run(
    session: Session,
    run: PersonalizationRunRow,
    *,
    reason: str,
    actor: str,
    user_id: int | None = None,
) -> bool:
    """End an active run with ``reason``; False when it had ended already (no change)."""
    assert reason in END_REASONS, reason
    before = run_snapshot(run)
    ended = session.execute(
        update(PersonalizationRunRow)
        .where(PersonalizationRunRow.id == run.id, PersonalizationRunRow.status == "active")
        .values(status="ended", end_reason=reason, ended_at=utcnow(), ended_by=user_id)
        .execution_options(synchronize_session=False)
    )
    if not getattr(ended, "rowcount", 0):
        return False
    session.refresh(run)
    if reason != "budget":
        _cancel_step_job(session, run, actor)
    audit.record(
        session,
        actor=actor,
        action="personalization_run.ended",
        entity_type="personalization_run",
        entity_id=run.id,
        before=before,
        after=run_snapshot(run) | {"reason": reason},
    )
    return True


def _cancel_step_job(session: Session, run: PersonalizationRunRow, actor: str) -> None:
    """Cancel the newest step's job if it is queued; ask it to stop if it is running."""
    step = newest_step(session, run.id)
    if step is None or step.job_id is None:
        return
    job = session.get_one(TuningJobRow, step.job_id, populate_existing=True)
    if job.status not in BUSY:
        return
    before = _job_snapshot(job)
    session.execute(
        update(TuningJobRow)
        .where(TuningJobRow.id == job.id, TuningJobRow.status == "queued")
        .values(status="cancelled", finished_at=utcnow())
        .execution_options(synchronize_session=False)
    )
    session.execute(
        update(TuningJobRow)
        .where(TuningJobRow.id == job.id)
        .values(cancel_requested=True)
        .execution_options(synchronize_session=False)
    )
    session.refresh(job)
    audit.record(
        session,
        actor=actor,
        action="tuning_job.cancelled"
        if job.status == "cancelled"
        else "tuning_job.cancel_requested",
        entity_type="tuning_job",
        entity_id=job.id,
        before=before,
        after=_job_snapshot(job) | {"why": f"personalization run {run.id} ended"},
    )


def end_runs(
    session: Session,
    *,
    reason: str,
    actor: str,
    subject_id: int | None = None,
    session_id: int | None = None,
    user_id: int | None = None,
) -> list[int]:
    """End the active runs of a subject (an approval) or of a session (its end)."""
    query = select(PersonalizationRunRow).where(PersonalizationRunRow.status == "active")
    if subject_id is not None:
        query = query.where(PersonalizationRunRow.subject_id == subject_id)
    if session_id is not None:
        query = query.where(PersonalizationRunRow.session_id == session_id)
    return [
        run.id
        for run in session.scalars(query).all()
        if end_run(session, run, reason=reason, actor=actor, user_id=user_id)
    ]
