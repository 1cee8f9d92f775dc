"""Evaluate a trial: the core pipeline on its stored samples and labels, with a threshold set."""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from ...core.accuracy import AccuracyConfig, report_dict
from ...core.pipeline import evaluate
from ...core.trial import Trial
from ...core.types import EXO_MODELS, ThresholdSet
from ..db.models import SubjectRow, ThresholdSetRow, TrialRow, VisitSessionRow
from ..errors import ConflictError, InvalidInputError, NotFoundError
from .samples import active_labels, core_trial, load_samples
from .trial_rows import (
    get_trial,
    require_every_chunk,
    trials_missing_chunks,
    trials_of_subject,
)

#: The accuracy window's defaults (ARCHITECTURE 2.3): 1 s before the label, one stride after.
DEFAULT_EARLY_S = AccuracyConfig().early_s
DEFAULT_LATE_STRIDES = AccuracyConfig().late_strides


def thresholds_for(
    session: Session, *, subject: SubjectRow, threshold_set_id: int | None
) -> tuple[ThresholdSet, dict[str, Any]]:
    """The subject's set ``threshold_set_id`` (None: Table I) and its id, source and version."""
    if threshold_set_id is None:
        if subject.exo_model not in EXO_MODELS:
            raise InvalidInputError(
                f"Subject {subject.code} wears a {subject.exo_model!r} exoskeleton, which has no "
                "Table I defaults: pass threshold_set_id."
            )
        return ThresholdSet.default(subject.exo_model), {"id": None, "source": "table_i"}
    row = session.get(ThresholdSetRow, threshold_set_id)
    if row is None or row.subject_id != subject.id:
        raise NotFoundError(
            f"Subject {subject.code} has no threshold set with id {threshold_set_id}."
        )
    try:
        thresholds = ThresholdSet.from_dict(row.document)
    except ValueError as exc:
        raise InvalidInputError(f"Threshold set {row.id} cannot be used: {exc}.") from None
    return thresholds, {"id": row.id, "source": "threshold_set", "version": row.version}


def evaluate_trial(
    session: Session,
    *,
    trial_id: int,
    threshold_set_id: int | None = None,
    early_s: float = DEFAULT_EARLY_S,
    late_strides: float = DEFAULT_LATE_STRIDES,
) -> dict[str, Any]:
    """Accuracy per transition, the detected/missed list and what the user feels, of one trial."""
    trial = get_trial(session, trial_id=trial_id)
    visit = session.get_one(VisitSessionRow, trial.session_id)
    subject = session.get_one(SubjectRow, visit.subject_id)
    thresholds, used = thresholds_for(session, subject=subject, threshold_set_id=threshold_set_id)
    samples = load_samples(session, trial=trial)
    if len(samples["time_s"]) < 2:
        raise ConflictError(f"Trial {trial.id} has no samples yet to evaluate.")
    require_every_chunk(session, trial=trial, what="evaluation")
    labels = active_labels(session, trial_id=trial.id)
    if not labels:
        raise ConflictError(f"Trial {trial.id} has no labels: label it before evaluating.")
    metadata = {
        "subject": subject.code,
        "exo_model": thresholds.exo_model,
        "sample_rate_hz": repr(trial.sample_rate_hz),
    }
    core = core_trial(samples, labels, metadata=metadata, name=f"trial {trial.id}")
    window = AccuracyConfig(early_s=early_s, late_strides=late_strides)
    try:
        report = evaluate([core], thresholds, window)
    except ValueError as exc:
        raise InvalidInputError(f"Trial {trial.id} cannot be evaluated: {exc}.") from None
    return report_dict(report) | {
        "window": {"early_s": window.early_s, "late_strides": window.late_strides},
        "trial_id": trial.id,
        "label_revision": trial.label_revision,
        "threshold_set": used | {"thresholds": thresholds.to_dict()["thresholds"]},
    }


def subject_trials(
    session: Session, *, subject: SubjectRow, trial_ids: list[int] | None = None
) -> list[tuple[TrialRow, Trial]]:
    """The subject's labelled trials (all, or those of ``trial_ids``) as core Trials, by id.

    A trial missing chunks is left out like an unlabelled one: its samples would join across
    the gap, and evaluating it alone is refused (``require_every_chunk``).
    """
    query = trials_of_subject(subject.id)
    if trial_ids is not None:
        query = query.where(TrialRow.id.in_(trial_ids))
    trials = list(session.scalars(query))
    gappy = trials_missing_chunks(session, [trial.id for trial in trials])
    out = []
    for trial in trials:
        if trial.id in gappy:
            continue
        labels = active_labels(session, trial_id=trial.id)
        samples = load_samples(session, trial=trial)
        if not labels or len(samples["time_s"]) < 2:
            continue
        metadata = {"subject": subject.code, "sample_rate_hz": repr(trial.sample_rate_hz)}
        out.append(
            (trial, core_trial(samples, labels, metadata=metadata, name=f"trial {trial.id}"))
        )
    return out
