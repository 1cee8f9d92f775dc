"""The one accuracy a subject has: what the device runs, over every labelled trial of the subject.

*Accuracy* (docs/api.md, "Accuracy"): the share of the labelled transitions that the FSM,
replayed with a threshold set, detects within the accuracy window (paper eq. 10), pooled over
every labelled trial of the subject that has all its chunks, with the false switches and the time
in a wrong mode of the same replay beside it. The subjects list shows it for what the device
runs (the approved set, else the Table I defaults), the report for both, the trial review for
one trial; a tuning job's before/after figures are on the job's own evaluation trials and say
so.

Pooling and the felt figures are computed here for every caller (``pooled``, ``felt``); the
per-trial evaluation is ``evaluation.evaluate_trial``. The subjects list asks for many subjects at
once: each answer is kept in memory, keyed by everything it depends on (the database, the set,
each labelled trial's label revision and chunks), so a list costs replays only after a change.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ...core.types import EXO_MODELS, TRANSITIONS
from ..db.models import (
    LabelRow,
    SampleChunkRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
    VisitSessionRow,
)
from ..errors import AppError
from ..lru import Lru
from .evaluation import evaluate_trial

TRANSITION_NAMES = [t.value for t in TRANSITIONS]
#: Subjects' answers kept (each a few numbers).
CACHE_SIZE = 4096

_cache: Lru[dict[str, Any] | None] = Lru(CACHE_SIZE)


def pooled(reports: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Correct/total per transition and overall, summed over per-trial evaluations."""
    out: dict[str, Any] = {}
    for name in [*TRANSITION_NAMES, "overall"]:
        parts = [r["overall"] if name == "overall" else r["transitions"][name] for r in reports]
        correct = sum(int(p["correct"]) for p in parts)
        total = sum(int(p["total"]) for p in parts)
        out[name] = {
            "correct": correct,
            "total": total,
            "accuracy": 100.0 * correct / total if total else None,
        }
    return out


def felt(reports: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """False switches (count, per minute) and time in a wrong mode, summed over trials."""
    labelled = sum(float(r.get("labelled_s") or 0.0) for r in reports)
    count = sum(int((r.get("false_switches") or {}).get("count") or 0) for r in reports)
    wrong = sum(float((r.get("wrong_mode") or {}).get("s") or 0.0) for r in reports)
    return {
        "false_switches": count,
        "per_min": count / (labelled / 60.0) if labelled > 0 else None,
        "wrong_mode_s": wrong,
        "wrong_mode_pct": 100.0 * wrong / labelled if labelled > 0 else None,
        "labelled_s": labelled,
    }


def _labelled_trials(session: Session, subject_ids: list[int]) -> dict[int, list[tuple[int, ...]]]:
    """Per subject: (trial id, label revision, chunks, highest seq) of each labelled trial."""
    chunks = (
        select(
            SampleChunkRow.trial_id.label("trial_id"),
            func.count().label("n"),
            func.max(SampleChunkRow.seq).label("last"),
        )
        .group_by(SampleChunkRow.trial_id)
        .subquery()
    )
    query = (
        select(
            VisitSessionRow.subject_id,
            TrialRow.id,
            TrialRow.label_revision,
            func.coalesce(chunks.c.n, 0),
            func.coalesce(chunks.c.last, -1),
        )
        .join(TrialRow, TrialRow.session_id == VisitSessionRow.id)
        .join(chunks, chunks.c.trial_id == TrialRow.id, isouter=True)
        .where(
            VisitSessionRow.subject_id.in_(subject_ids),
            TrialRow.id.in_(
                select(LabelRow.trial_id).where(LabelRow.deleted_at.is_(None)).distinct()
            ),
        )
        .order_by(TrialRow.id)
    )
    out: dict[int, list[tuple[int, ...]]] = {i: [] for i in subject_ids}
    for subject_id, *trial in session.execute(query):
        out[subject_id].append(tuple(int(x) for x in trial))
    return out


def _evaluate(session: Session, trial_ids: list[int], set_id: int | None) -> dict[str, Any] | None:
    reports = []
    for trial_id in trial_ids:
        try:
            reports.append(evaluate_trial(session, trial_id=trial_id, threshold_set_id=set_id))
        except AppError:  # missing chunks, no samples: not evaluable, as in the report
            continue
    if not reports:
        return None
    overall = pooled(reports)["overall"]
    return {
        "accuracy": overall["accuracy"],
        "detected": overall["correct"],
        "labelled": overall["total"],
        "trials": len(reports),
        **{k: v for k, v in felt(reports).items() if k != "labelled_s"},
    }


def device_accuracy(
    session: Session, *, subjects: Sequence[SubjectRow]
) -> dict[int, dict[str, Any] | None]:
    """Per subject: the accuracy of what its device runs over its labelled trials (None: none).

    ``{"accuracy": percent or None, "detected", "labelled", "trials", "false_switches",
    "per_min", "wrong_mode_s", "wrong_mode_pct", "set": "approved" | "table_i", "version"}``.
    """
    if not subjects:
        return {}
    ids = [s.id for s in subjects]
    trials = _labelled_trials(session, ids)
    approved_sets = {
        row.subject_id: row
        for row in session.scalars(
            select(ThresholdSetRow).where(
                ThresholdSetRow.subject_id.in_(ids), ThresholdSetRow.status == "approved"
            )
        )
    }
    url = str(session.get_bind().engine.url)
    out: dict[int, dict[str, Any] | None] = {}
    for subject in subjects:
        approved = approved_sets.get(subject.id)
        if approved is None and subject.exo_model not in EXO_MODELS:
            out[subject.id] = None  # no Table I defaults for this exoskeleton: nothing runs
            continue
        set_key = ("table_i", subject.exo_model) if approved is None else ("set", approved.id)
        key = (url, subject.id, set_key, tuple(trials[subject.id]))
        kept, value = _cache.lookup(key)
        if kept:
            out[subject.id] = value
            continue
        found = _evaluate(
            session, [t[0] for t in trials[subject.id]], None if approved is None else approved.id
        )
        if found is not None:
            found |= {
                "set": "table_i" if approved is None else "approved",
                "version": None if approved is None else approved.version,
            }
        _cache.put(key, found)
        out[subject.id] = found
    return out
