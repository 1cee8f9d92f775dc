"""A personalization run as the API shows it: steps, candidate, budget spent, what it waits for."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from ...core.types import EXO_MODELS, ThresholdSet
from ..db.models import (
    PersonalizationRunRow,
    PersonalizationStepRow,
    SubjectRow,
    ThresholdSetRow,
    TuningJobRow,
)
from .personalization_end import BUSY
from .personalization_steps import evaluations_of, run_pairs
from .threshold_sets import approved_set_at, emails_of

ENDINGS = {
    "approved": "a threshold set of the subject was approved",
    "stopped": "a clinician stopped it",
    "budget": "its evaluation budget is spent",
    "session_ended": "its session ended",
}


def _thresholds(row: ThresholdSetRow | None) -> dict[str, float] | None:
    if row is None:
        return None
    return {str(k): float(v) for k, v in row.document["thresholds"].items()}


def _best_j(job: TuningJobRow | None) -> dict[str, float | None]:
    """Pair → the step's best J (None for a pair that did not run, or no result yet)."""
    result = (job.result if job is not None else None) or {}
    if "best_j_by_pair" in result:
        return dict(result["best_j_by_pair"])
    if "pair" in result and "best_j" in result:
        return {str(result["pair"]): result["best_j"]}
    return {}


def _reason(job: TuningJobRow | None) -> str:
    """The job's verdict reason, why it proposed no set, or its error ('' while it runs)."""
    if job is None:
        return ""
    if job.status in BUSY:
        return ""
    result = job.result or {}
    proposed = result.get("threshold_set") or {}
    if proposed and not proposed.get("proposed"):
        return str(proposed.get("message") or "")
    proof = result.get("proof") or {}
    if proof.get("reason"):
        return str(proof["reason"])
    return job.error or ""


def _changed(
    before: dict[str, float] | None, after: dict[str, float] | None
) -> dict[str, list[float]]:
    if before is None or after is None:
        return {}
    return {t: [before[t], v] for t, v in after.items() if t in before and before[t] != v}


def run_view(session: Session, run: PersonalizationRunRow) -> dict[str, Any]:
    """The fields of ``RunOut``."""
    steps = list(
        session.scalars(
            select(PersonalizationStepRow)
            .where(PersonalizationStepRow.run_id == run.id)
            .order_by(PersonalizationStepRow.number)
        )
    )
    jobs = {
        j.id: j
        for j in session.scalars(
            select(TuningJobRow).where(TuningJobRow.id.in_([s.job_id for s in steps if s.job_id]))
        )
    }
    set_ids = [s.threshold_set_id for s in steps if s.threshold_set_id] + [run.candidate_set_id]
    sets = {
        r.id: r
        for r in session.scalars(
            select(ThresholdSetRow).where(ThresholdSetRow.id.in_([i for i in set_ids if i]))
        )
    }
    subject = session.get_one(SubjectRow, run.subject_id)
    started_from = _started_from(session, run, subject)
    step_views: list[dict[str, Any]] = []
    before = None if started_from is None else started_from["thresholds"]
    for step in steps:
        job = jobs.get(step.job_id) if step.job_id else None
        view = _step_view(session, step, job, sets.get(step.threshold_set_id or -1), before)
        before = view["thresholds"] or before
        step_views.append(view)
    emails = emails_of(session, [run.created_by])
    return {
        "id": run.id,
        "session_id": run.session_id,
        "subject_id": run.subject_id,
        "subject_code": subject.code,
        "method": run.method,
        "pairs": list(run.pairs),
        "budget_per_pair": run.budget_per_pair,
        "step_iterations": run.step_iterations,
        "quiet_s": run.quiet_s,
        "status": run.status,
        "end_reason": run.end_reason,
        "created_by_email": emails.get(run.created_by) if run.created_by else None,
        "created_at": run.created_at,
        "ended_at": run.ended_at,
        "waiting_for": _waiting_for(run, steps, jobs),
        "evaluations": _spent(run, step_views),
        "candidate": _candidate(run, steps, sets),
        "started_from": started_from,
        "steps": step_views,
    }


def _started_from(
    session: Session, run: PersonalizationRunRow, subject: SubjectRow
) -> dict[str, Any] | None:
    """The set approved when the run started (its steps' base), else the Table I defaults."""
    row = approved_set_at(session, subject_id=run.subject_id, moment=run.created_at)
    if row is not None:
        return {"set_id": row.id, "version": row.version, "thresholds": _thresholds(row)}
    if subject.exo_model not in EXO_MODELS:
        return None  # no approved set and no Table I: nothing to compare the first step with
    defaults = ThresholdSet.default(subject.exo_model).to_dict()["thresholds"]
    return {
        "set_id": None,
        "version": None,
        "thresholds": {str(k): float(v) for k, v in defaults.items()},
    }


def _step_view(
    session: Session,
    step: PersonalizationStepRow,
    job: TuningJobRow | None,
    row: ThresholdSetRow | None,
    before: dict[str, float] | None,
) -> dict[str, Any]:
    after = _thresholds(row)
    best = _best_j(job)
    trained = max(len(step.trial_ids), 1)  # every step trains on one trial at least
    return {
        "number": step.number,
        "job_id": step.job_id,
        "job_status": job.status if job is not None else None,
        "trial_ids": list(step.trial_ids),
        "created_at": step.created_at,
        "set_id": step.threshold_set_id,
        "thresholds": after,
        "best_j": best,
        "best_j_per_trial": {p: None if j is None else j / trained for p, j in best.items()},
        "changed": _changed(before, after),
        "reason": _reason(job),
        "evaluations": evaluations_of(session, step.job_id),
    }


def _spent(run: PersonalizationRunRow, steps: list[dict[str, Any]]) -> dict[str, int]:
    """Pair → BO points of the newest succeeded step (0 before the first)."""
    spent = {p.value: 0 for p in run_pairs(run)}
    for view in reversed(steps):
        if view["job_status"] == "succeeded":
            done: dict[str, int] = view["evaluations"]
            return spent | done
    return spent


def _candidate(
    run: PersonalizationRunRow,
    steps: list[PersonalizationStepRow],
    sets: dict[int, ThresholdSetRow],
) -> dict[str, Any] | None:
    row = sets.get(run.candidate_set_id) if run.candidate_set_id else None
    if row is None:
        return None
    number = next((s.number for s in steps if s.threshold_set_id == row.id), None)
    return {
        "set_id": row.id,
        "version": row.version,
        "step": number,
        "thresholds": _thresholds(row),
    }


def _waiting_for(
    run: PersonalizationRunRow,
    steps: list[PersonalizationStepRow],
    jobs: dict[int, TuningJobRow],
) -> str:
    """One sentence for the page: why the run ended, what runs, or what it waits for."""
    if run.status == "ended":
        return f"Nothing: the run ended because {ENDINGS.get(run.end_reason or '', 'it ended')}."
    newest = steps[-1] if steps else None
    job = jobs.get(newest.job_id) if newest is not None and newest.job_id else None
    if newest is not None and job is not None and job.status in BUSY:
        return (
            f"Step {newest.number} is tuning on {len(newest.trial_ids)} labelled trial(s) "
            f"(tuning job {job.id}, {job.status})."
        )
    return (
        "A stopped trial with labels: mark its labels done, or leave them unchanged for "
        f"{run.quiet_s:g} s after the stop, and the next step starts."
    )
