"""What the report shows of a subject: sessions and trials, accuracy, threshold history, cycles.

Every number comes from an existing service: trial counts from ``subjects.list_trials``,
accuracy from ``evaluation.evaluate_trial`` (pooled over the labelled trials here), the
threshold history from ``threshold_sets.set_views`` and the audit log (an approved run
candidate's live proof from ``runs.approval_lines``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from ...core.pipeline import process_trial
from ...core.trial import Trial
from ...core.types import EXO_MODELS, TRANSITIONS, Mode, ThresholdSet
from ..db.models import AuditEventRow, SubjectRow
from ..errors import AppError
from ..services import subjects as subjects_service
from ..services.evaluation import evaluate_trial, subject_trials
from ..services.plots.common import unit
from ..services.sessions import list_sessions
from ..services.subject_accuracy import felt, pooled
from ..services.threshold_sets import approved_set, list_sets, set_views
from .runs import approval_lines
from .trajectories import FloatArray, ModeTrajectory, trajectories, trial_cycles

TRANSITION_NAMES = [t.value for t in TRANSITIONS]
log = logging.getLogger(__name__)


def sessions_and_trials(session: Session, *, subject: SubjectRow) -> list[dict[str, Any]]:
    """The subject's sessions, oldest first, each with its trials (samples, duration, labels).

    A trial is shown by its number and id, never its name (the uploaded file's name).
    """
    visits = list_sessions(session, subject_id=subject.id, limit=10_000)[::-1]
    trials = subjects_service.list_trials(session, subject_id=subject.id)
    out = []
    for visit in visits:
        own = [t for t in trials if t["session_id"] == visit["id"]]
        rows = []
        for t in own:
            rate = t["sample_rate_hz"]
            duration_s = t["sample_count"] / rate if rate and t["sample_count"] else None
            # not the trial's name: an uploaded file's name may hold a person's name
            shown = {k: v for k, v in t.items() if k != "name"}
            rows.append(shown | {"duration_s": duration_s, "labelled": t["label_count"] > 0})
        out.append(
            {
                "id": visit["id"],
                "started_at": visit["started_at"],
                "status": "open" if visit["ended_at"] is None else "ended",
                "device": visit["device_serial"],
                "trials": rows,
                "samples": sum(t["sample_count"] for t in own),
                "duration_s": sum(r["duration_s"] or 0.0 for r in rows),
                "labelled": sum(1 for r in rows if r["labelled"]),
            }
        )
    return out


def accuracy(session: Session, *, subject: SubjectRow, trial_ids: list[int]) -> dict[str, Any]:
    """Accuracy per transition, false switches and wrong-mode time: Table I and the approved set.

    Each labelled trial is evaluated by ``evaluate_trial`` (as ``GET /trials/{id}/evaluation``
    does); a trial it refuses (missing chunks, …) is listed with the reason.
    """
    approved = approved_set(session, subject_id=subject.id)
    columns: list[dict[str, Any]] = []
    skipped: dict[int, str] = {}
    candidates: list[tuple[str, int | None, str | None]] = [
        (
            "Table I defaults",
            None,
            None
            if subject.exo_model in EXO_MODELS
            else f"the {subject.exo_model!r} exoskeleton has no Table I defaults",
        ),
        (
            "approved set" if approved is None else f"approved set v{approved.version}",
            None if approved is None else approved.id,
            "no approved threshold set yet" if approved is None else None,
        ),
    ]
    for title, set_id, missing in candidates:
        column: dict[str, Any] = {"title": title, "missing": missing, "counts": None, "felt": None}
        if missing is None:
            reports = []
            for trial_id in trial_ids:
                try:
                    reports.append(
                        evaluate_trial(session, trial_id=trial_id, threshold_set_id=set_id)
                    )
                except AppError as exc:
                    skipped[trial_id] = exc.message
            column["counts"] = pooled(reports) if reports else None
            column["felt"] = felt(reports) if reports else None
            column["n_trials"] = len(reports)
        columns.append(column)
    return {
        "transitions": TRANSITION_NAMES,
        "columns": columns,
        "skipped": sorted(skipped.items()),
        "n_trials": len(trial_ids),
    }


def _approval_entries(session: Session, set_ids: list[int]) -> dict[int, AuditEventRow]:
    """The audit entry of each set's approval or rejection, by set id."""
    if not set_ids:
        return {}
    query = (
        select(AuditEventRow)
        .where(
            AuditEventRow.entity_type == "threshold_set",
            AuditEventRow.entity_id.in_([str(i) for i in set_ids]),
            AuditEventRow.action.in_(["threshold_set.approved", "threshold_set.rejected"]),
        )
        .order_by(AuditEventRow.id)
    )
    return {int(e.entity_id or 0): e for e in session.scalars(query)}


def threshold_history(session: Session, *, subject: SubjectRow) -> dict[str, Any]:
    """Every threshold-set version (oldest first): status, values, who proposed and decided,
    and for an approved run candidate its live proof (``runs.approval_line``)."""
    rows = list_sets(session, subject_id=subject.id)[::-1]
    entries = _approval_entries(session, [r.id for r in rows])
    live = approval_lines(session, subject=subject, entries=entries)
    defaults = ThresholdSet.default(subject.exo_model) if subject.exo_model in EXO_MODELS else None
    versions = []
    for view in set_views(session, rows):
        entry = entries.get(view["id"])
        versions.append(
            view
            | {
                "values": view["document"].get("thresholds", {}),
                "proposed_by": view["created_by_email"]
                or ("system" if view["created_by"] is None else f"user {view['created_by']}"),
                "decided_by_text": view["decided_by_email"]
                or (None if view["decided_by"] is None else f"user {view['decided_by']}"),
                "audit_id": None if entry is None else entry.id,
                "audit_actor": None if entry is None else entry.actor,
                "live_proof": live.get(view["id"]),
            }
        )
    return {
        "transitions": TRANSITION_NAMES,
        "units": {t.value: unit(t) for t in TRANSITIONS},
        "defaults": None if defaults is None else {t.value: defaults[t] for t in TRANSITIONS},
        "versions": versions,
    }


def labelled_trials(session: Session, *, subject: SubjectRow) -> list[tuple[int, Trial]]:
    """The subject's labelled trials with samples, as core trials, by id."""
    return [(row.id, core) for row, core in subject_trials(session, subject=subject)]


def mode_trajectories(
    session: Session, *, subject: SubjectRow, loaded: Sequence[tuple[int, Trial]]
) -> tuple[list[ModeTrajectory], list[str]]:
    """Per mode the subject's cycles vs the reference; and the trials that could not be cut."""
    approved = approved_set(session, subject_id=subject.id)
    try:
        thresholds = (
            ThresholdSet.from_dict(approved.document)
            if approved is not None
            else ThresholdSet.default(subject.exo_model)
        )
    except ValueError as exc:
        return [], [f"no detector settings to cut cycles with ({exc})"]
    per_trial: list[dict[Mode, list[FloatArray]]] = []
    problems = []
    for trial_id, core in loaded:
        try:
            per_trial.append(trial_cycles(core, process_trial(core, thresholds).events))
        except ValueError as exc:  # the pipeline refuses the trial, and says why
            problems.append(f"trial {trial_id}: {exc}")
        except Exception as exc:  # a bug on an odd trial: logged and noted, the report goes on
            log.exception("report: the cycles of trial %s could not be cut", trial_id)
            problems.append(f"trial {trial_id}: its cycles could not be cut ({type(exc).__name__})")
    return trajectories(per_trial), problems
