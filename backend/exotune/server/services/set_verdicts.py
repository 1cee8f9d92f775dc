"""The verdict on a threshold set as the set records it (``metrics``), for every kind of set.

A tuning job's set carries its job's proof (``jobs/runner``). A set that no job judged here —
proposed by hand, imported from a subject archive (whatever verdict the zip carried: it is
the exporting server's word), or proposed by a job that ran before proofs were recorded — is
judged with the same core judge (``core.tuning.proof.judge_untrained`` → ``core.verdict
.judge``): against the subject's approved set, else its exoskeleton's Table I defaults, on
every labelled trial of the subject that has all its chunks (none of them trained the set).
A manual set is judged when it is proposed, the others when they are approved; a judged set
is judged again at approval when the approved set it was compared with is no longer the one
in use (``metrics.judged.against``).

What approving a set not offered must confirm (``metrics.approve_despite``) is its
regressions, or, with none, the verdict's reason: "it changes no threshold", "… it changes
nothing", or, for a set that cannot be judged (no labelled trial), ``UNPROVEN``.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from ...core.accuracy import AccuracyReport
from ...core.tuning.proof import judge_untrained
from ...core.types import ThresholdSet
from ...core.verdict import Verdict, judge
from ..db.models import SubjectRow, ThresholdSetRow
from ..serialization import jsonable
from .evaluation import subject_trials

#: How the verdict (core.verdict) begins a reason when not offered.
NOT_OFFERED = "Not offered: "
#: What approving a set that could not be judged (no labelled trial) confirms.
UNPROVEN = "there is no unseen trial to prove it on (label more trials)"


def without_verdict_word(reason: str) -> str:
    """The verdict's reason without its leading "Not offered: " (the caller says what it means)."""
    return reason.removeprefix(NOT_OFFERED)


def verdict_metrics(proof: dict[str, Any]) -> dict[str, Any]:
    """The verdict on unseen trials as the set records it, and what an approval must confirm.

    ``approve_despite`` is what the approve request must name to approve a set that is not
    offered: its regressions, or, when it has none (it changes nothing on the unseen trials,
    or there are none), the reason itself. Empty for an offered set.
    """
    regressions = list(proof["regressions"])
    despite: list[str] = []
    if not proof["offered"]:
        despite = regressions or [without_verdict_word(proof["reason"]).rstrip(".")]
    switches, wrong = proof["deltas"]["false_switches"], proof["deltas"]["wrong_mode_s"]
    return {
        "offered": bool(proof["offered"]),
        "reason": proof["reason"],
        "regressions": regressions,
        "approve_despite": despite,
        "proof_basis": proof["basis"],
        "proof_trials": list(proof["trials"]),
        "before_false_switches": switches["before"],
        "after_false_switches": switches["after"],
        "before_false_switches_per_min": switches["per_min_before"],
        "after_false_switches_per_min": switches["per_min_after"],
        "before_wrong_mode_s": wrong["before"],
        "after_wrong_mode_s": wrong["after"],
    }


def against(base_row: ThresholdSetRow | None, subject: SubjectRow) -> dict[str, Any]:
    """What a set is judged against: the approved set (id, version), else Table I."""
    if base_row is None:
        return {"table_i": subject.exo_model}
    return {"threshold_set_id": base_row.id, "version": base_row.version}


def needs_judging(
    row: ThresholdSetRow, base_row: ThresholdSetRow | None, subject: SubjectRow
) -> bool:
    """True for a set without a verdict of this server's, or judged against another approved set."""
    metrics = row.metrics
    if "judged" in metrics:  # judged here (an import drops the key: archive_sets)
        return bool(metrics["judged"].get("against") != against(base_row, subject))
    own_job_verdict = row.tuning_job_id is not None and "offered" in metrics
    return not own_job_verdict or "imported" in metrics


def judge_set(
    session: Session,
    *,
    subject: SubjectRow,
    thresholds: ThresholdSet,
    base_row: ThresholdSetRow | None,
    at: str,
) -> dict[str, Any]:
    """The metrics of a set no tuning job judged: its verdict on the subject's labelled trials.

    ``base_row`` is the subject's approved set (None: the Table I defaults); ``at`` says
    when it was judged ("proposal" or "approval").
    """
    base = _base(subject, base_row)
    if base is None:
        verdict = _unjudged(
            f"subject {subject.code} has no approved set and its {subject.exo_model!r} "
            "exoskeleton no Table I defaults to compare with"
        )
    else:
        trials = [trial for _, trial in subject_trials(session, subject=subject)]
        verdict = judge_untrained(trials, base, thresholds)
    proof = jsonable(verdict.to_dict())
    overall = (verdict.before.overall().accuracy, verdict.after.overall().accuracy)
    return verdict_metrics(proof) | {
        "before_overall_accuracy": None if overall[0] != overall[0] else overall[0],
        "after_overall_accuracy": None if overall[1] != overall[1] else overall[1],
        "proof_notes": list(proof["notes"]),
        "judged": {"at": at, "against": against(base_row, subject)},
    }


def _base(subject: SubjectRow, base_row: ThresholdSetRow | None) -> ThresholdSet | None:
    if base_row is not None:
        return ThresholdSet.from_dict(base_row.document)
    try:
        return ThresholdSet.default(subject.exo_model)
    except ValueError:
        return None


def _unjudged(why: str) -> Verdict:
    empty = AccuracyReport(())
    return judge(empty, empty, basis="none", trials=(), changed=True, notes=(why,))
