"""The subject's personalization runs in the report, and the live proof of their candidates.

A run is shown as ``GET /personalization-runs/{id}`` shows it (``personalization_views.run_view``)
and its candidates' live proof is the scoreboard's (``scoreboard.scoreboard``, the numbers of
``GET /personalization-runs/{id}/scoreboard``), read without writing: the report is a read,
so a missing or stale score row is scored for the report but not stored. The threshold
history's line on an approved candidate comes from its approval's audit entry (the live
regressions the approver confirmed) and from ``live_proof.live_proof`` judged at report
time against the set that approval replaced — the audit entry keeps no numbers or gains.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ...core.types import ThresholdSet
from ..db.models import (
    AuditEventRow,
    PersonalizationRunRow,
    PersonalizationStepRow,
    ShadowScoreRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
)
from ..services.approvals import LIVE_PREFIX
from ..services.live_proof import live_proof
from ..services.personalization_views import ENDINGS, run_view
from ..services.scoreboard import scoreboard

#: The scoreboard's sums the report shows, in its rows' order, with their titles.
PROOF_ROWS = (
    ("labelled", "labelled transitions"),
    ("detected", "detected"),
    ("missed", "missed"),
    ("false_switches", "false switches"),
    ("wrong_mode_s", "time in a wrong mode (s)"),
)


def _subject_runs(session: Session, subject_id: int) -> list[PersonalizationRunRow]:
    query = (
        select(PersonalizationRunRow)
        .where(PersonalizationRunRow.subject_id == subject_id)
        .order_by(PersonalizationRunRow.id)
    )
    return list(session.scalars(query))


def runs_version(session: Session, *, subject_id: int) -> tuple[Any, ...]:
    """What changes whenever the report's runs can change: runs, steps, stored scores.

    Not all of it is audited: a step's set recorded after its run ended, and the scoreboard's
    stored rows, are not.
    """
    runs = session.execute(
        select(
            PersonalizationRunRow.id,
            PersonalizationRunRow.status,
            PersonalizationRunRow.candidate_set_id,
            PersonalizationRunRow.ended_at,
        )
        .where(PersonalizationRunRow.subject_id == subject_id)
        .order_by(PersonalizationRunRow.id)
    ).all()
    ids = [r.id for r in runs] or [-1]
    steps = session.execute(
        select(PersonalizationStepRow.id, PersonalizationStepRow.threshold_set_id)
        .where(PersonalizationStepRow.run_id.in_(ids))
        .order_by(PersonalizationStepRow.id)
    ).all()
    scores = session.execute(
        select(func.max(ShadowScoreRow.updated_at), func.count(ShadowScoreRow.id)).where(
            ShadowScoreRow.run_id.in_(ids)
        )
    ).one()
    return (tuple(tuple(r) for r in runs), tuple(tuple(r) for r in steps), *scores)


def _trial_text(number: int | None, trial_id: int) -> str:
    return f"trial {number} (id {trial_id})" if number is not None else f"trial id {trial_id}"


def _proof(
    candidate: dict[str, Any],
    unseen: dict[str, Any],
    verdict: dict[str, Any] | None,
    numbers: dict[int, int],
    *,
    current: bool,
) -> dict[str, Any]:
    """One candidate's live proof as the scoreboard answers it, its trials by number."""
    return {
        "set_id": candidate["set_id"],
        "version": candidate["version"],
        "step": candidate["step"],
        "current": current,
        "trial_ids": list(unseen["trial_ids"]),
        "trials": [_trial_text(numbers.get(t), t) for t in unseen["trial_ids"]],
        "approved": unseen["approved"],
        "candidate": unseen["candidate"],
        "verdict": verdict,
        "ready_to_sign": bool(verdict is not None and verdict["offered"]),
    }


def _board(session: Session, run: PersonalizationRunRow) -> dict[str, Any]:
    """The run's scoreboard (read only) shaped for the report: the base, each candidate's proof."""
    board = scoreboard(session, run_id=run.id, store=False)
    numbers = {t["trial_id"]: t["number"] for t in board["trials"]}
    approved = board["approved"]
    proofs = []
    if board["candidate"] is not None:
        proofs.append(
            _proof(board["candidate"], board["unseen"], board["verdict"], numbers, current=True)
        )
    for earlier in board["earlier_candidates"]:
        proofs.append(
            _proof(earlier, earlier["unseen"], earlier["verdict"], numbers, current=False)
        )
    return {
        "base": "Table I defaults"
        if approved["set_id"] is None
        else f"approved set v{approved['version']}",
        "base_set_id": approved["set_id"],
        "proofs": proofs,
        "problem": None,
    }


def _candidate_status(session: Session, view: dict[str, Any]) -> str | None:
    candidate = view["candidate"]
    if candidate is None:
        return None
    return session.get_one(ThresholdSetRow, candidate["set_id"]).status


def personalization_runs(
    session: Session, *, subject: SubjectRow, approval_lines: dict[int, str]
) -> list[dict[str, Any]]:
    """The subject's runs, oldest first: what each did and its candidates' live proof.

    ``approval_lines``: the history's live-proof line of each approved version (by set id),
    shown for a candidate that was approved. Its proof table stays: the scoreboard compares a
    run's candidates with the set approved when the run started, the one it replaced.
    """
    out = []
    for run in _subject_runs(session, subject.id):
        view = run_view(session, run)
        try:
            board = _board(session, run)
        except ValueError as exc:  # a set the pipeline refuses: the run is listed, without proof
            board = {"base": None, "base_set_id": None, "proofs": [], "problem": str(exc)}
        candidate = view["candidate"]
        status = _candidate_status(session, view)
        signed = candidate is not None and status in ("approved", "superseded")
        out.append(
            view
            | board
            | {
                "ending": ENDINGS.get(run.end_reason or "") if run.status == "ended" else None,
                "n_steps": len(view["steps"]),
                "candidate_status": status,
                "signed": signed,
                "approval_line": approval_lines.get(candidate["set_id"]) if signed else None,
            }
        )
    return out


def _proposed_by_runs(session: Session, subject_id: int) -> set[int]:
    """The ids of the sets a step of the subject's runs proposed, or that are a run's candidate."""
    runs = _subject_runs(session, subject_id)
    steps = session.scalars(
        select(PersonalizationStepRow.threshold_set_id).where(
            PersonalizationStepRow.run_id.in_([r.id for r in runs] or [-1])
        )
    )
    return {i for i in steps if i is not None} | {
        r.candidate_set_id for r in runs if r.candidate_set_id is not None
    }


def _base_of(
    session: Session, subject: SubjectRow, after: dict[str, Any]
) -> tuple[ThresholdSet, str]:
    """The set an approval replaced (its audit entry's ``superseded_set_id``), else Table I."""
    replaced_id = after.get("superseded_set_id")
    row = session.get(ThresholdSetRow, replaced_id) if isinstance(replaced_id, int) else None
    if row is None:
        return ThresholdSet.default(subject.exo_model), "the Table I defaults"
    return ThresholdSet.from_dict(row.document), f"v{row.version}, the set it replaced"


def _trials_phrase(numbers: list[int | None], ids: list[int]) -> str:
    """`` (trial 5; id 20)``, `` (trials 4, 5; ids 19, 20)``; empty for no trial."""
    if not ids:
        return ""
    many = "s" if len(ids) > 1 else ""
    shown = ", ".join("?" if n is None else str(n) for n in numbers)
    return f" (trial{many} {shown}; id{many} {', '.join(str(i) for i in ids)})"


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


def approval_line(
    session: Session, *, subject: SubjectRow, row: ThresholdSetRow, entry: AuditEventRow
) -> str | None:
    """The live-proof line of an approved set a run proposed (None: no run proposed it).

    The live regressions the approver confirmed are the audit entry's (recorded at approval);
    the unseen trials, the gains and whether it is better are judged now (the entry keeps
    none of them), against the set the approval replaced.
    """
    after = entry.after or {}
    base, base_text = _base_of(session, subject, after)
    proof = live_proof(session, set_row=row, against=base)
    if proof is None:
        return None
    numbers = dict(
        session.execute(
            select(TrialRow.id, TrialRow.number).where(TrialRow.id.in_(proof.trial_ids or [-1]))
        ).all()
    )
    where = _count(len(proof.trial_ids), "unseen live trial") + _trials_phrase(
        [numbers.get(t) for t in proof.trial_ids], list(proof.trial_ids)
    )
    recorded = after.get("live_regressions")  # absent: approved before exotune recorded it
    verdict = proof.verdict
    if recorded:
        confirmed = "; ".join(LIVE_PREFIX + str(p) for p in recorded)
        return (
            f"Approved despite a live regression: the approver confirmed “{confirmed}” "
            f"(recorded at approval). Judged now on {where} against {base_text}: {verdict.reason}"
        )
    at_approval = "" if recorded is None else "; no live regression at approval"
    if verdict.offered:
        return (
            f"Approved with live proof: candidate better on {where} than {base_text} — it "
            f"{'; '.join(verdict.gains)}, and is worse in nothing (judged now{at_approval})."
        )
    return (
        f"Approved without live proof: {verdict.reason} "
        f"(judged now on {where} against {base_text}{at_approval})."
    )


def approval_lines(
    session: Session, *, subject: SubjectRow, entries: dict[int, AuditEventRow]
) -> dict[int, str]:
    """Set id → the live-proof line of each approved (or since superseded) run candidate."""
    out = {}
    for set_id in sorted(_proposed_by_runs(session, subject.id)):
        entry = entries.get(set_id)
        if entry is None or entry.action != "threshold_set.approved":
            continue
        row = session.get_one(ThresholdSetRow, set_id)
        try:
            line = approval_line(session, subject=subject, row=row, entry=entry)
        except ValueError as exc:  # a set the pipeline refuses
            line = f"The live proof could not be judged: {exc}."
        if line is not None:
            out[set_id] = line
    return out
