"""The live proof of a set a personalization run's step proposed: judged on the live trials.

The trials are the scored trials of the run's session that the step did not train on (the
scoreboard's "unseen" trials, services/scoreboard.py); the judge is
``core.tuning.proof.judge_untrained`` against the subject's approved set now (or Table I), as
the approval of such a set requires (services/approvals.py), or against another base: the
report judges an approved candidate against the set its approval replaced. (The scoreboard
compares with the set approved at its run's start; while the run is active, the same set.)
"""

from __future__ import annotations

from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from ...core.tuning.proof import judge_untrained
from ...core.types import ThresholdSet
from ...core.verdict import Verdict
from ..db.models import PersonalizationRunRow, PersonalizationStepRow, SubjectRow, ThresholdSetRow
from .scoreboard import SessionTrials, session_trials
from .threshold_sets import base_thresholds


@dataclass(frozen=True)
class LiveProof:
    """A set's live verdict, the run it comes from and the unseen trials it was judged on."""

    verdict: Verdict
    run_id: int
    trial_ids: tuple[int, ...]


def _run_of(
    session: Session, set_row: ThresholdSetRow
) -> tuple[PersonalizationRunRow | None, PersonalizationStepRow | None]:
    """The run whose newest step proposed the set (or whose candidate it is), and that step."""
    step = session.scalar(
        select(PersonalizationStepRow)
        .where(PersonalizationStepRow.threshold_set_id == set_row.id)
        .order_by(PersonalizationStepRow.id.desc())
        .limit(1)
    )
    if step is not None:
        return session.get_one(PersonalizationRunRow, step.run_id), step
    run = session.scalar(  # a candidate no step proposed (none does today): trained on none
        select(PersonalizationRunRow)
        .where(PersonalizationRunRow.candidate_set_id == set_row.id)
        .order_by(PersonalizationRunRow.id.desc())
        .limit(1)
    )
    return run, None


def live_proof(
    session: Session, *, set_row: ThresholdSetRow, against: ThresholdSet | None = None
) -> LiveProof | None:
    """The live proof of a set a run's step proposed (the newest such step), else None.

    Judged on the scored trials of the run's session that step did not train on, against
    ``against`` (None: the subject's approved set now, or Table I): the same proof whether
    the set is the run's candidate now or an earlier step's that a later one replaced.
    """
    run, step = _run_of(session, set_row)
    if run is None:
        return None
    subject = session.get_one(SubjectRow, run.subject_id)
    # Approving judges the set against what it would replace: the approved set now (which for
    # a set of an earlier run may be newer than the one that run compared with).
    base = against if against is not None else base_thresholds(session, subject=subject)
    trained_on = set(step.trial_ids) if step is not None else set()
    trials = SessionTrials(session, subject)
    unseen = [
        f.row
        for f in session_trials(session, run.session_id)
        if f.scorable and f.row.id not in trained_on
    ]
    proposal = ThresholdSet.from_dict(set_row.document)
    verdict = judge_untrained([trials.get(t) for t in unseen], base, proposal, basis="live trials")
    return LiveProof(verdict, run.id, tuple(t.id for t in unseen))


def live_verdict(session: Session, *, set_row: ThresholdSetRow) -> Verdict | None:
    """The live verdict an approval of the set must acknowledge (None: no run proposed it)."""
    proof = live_proof(session, set_row=set_row)
    return None if proof is None else proof.verdict
