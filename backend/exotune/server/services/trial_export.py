"""Export stored trials as exotune CSV or Parquet files, and the cohort as one tidy CSV.

A stored trial becomes a core Trial the way evaluation builds it (samples decoded from
its chunks, the ground-truth mode per sample from its active labels), plus the
device's ``fsm_mode``; the file formats and the cohort columns are in docs/export.md.
"""

from __future__ import annotations

import csv
import io
import math
from collections import Counter
from dataclasses import dataclass, replace

import numpy as np
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ... import __version__
from ...core.accuracy import AccuracyReport
from ...core.pipeline import evaluate
from ...core.trial import Trial, gt_transitions
from ...core.trialio import format_trial
from ...core.trialio.schema import MAX_SAMPLE_RATE_TOLERANCE, SAMPLE_RATE_TOLERANCE
from ...core.trialio.validate import needed_tolerance
from ...core.types import EXO_MODELS, ICF, ICF_OF, TRANSITIONS, ThresholdSet, Transition
from ...interchange.parquet import trial_to_parquet
from ..db.base import utcnow
from ..db.models import SampleChunkRow, SubjectRow, TrialRow, VisitSessionRow
from ..errors import ConflictError, InvalidInputError, NotFoundError
from .archive import iso, trial_key
from .codes import exportable_code, spreadsheet_cell
from .evaluation import subject_trials, thresholds_for
from .samples import active_labels, core_trial, load_samples
from .threshold_sets import approved_set
from .trial_rows import TIME_ORIGIN_KEY, get_trial, require_every_chunk, time_origin_s

#: The ``source`` of an exported trial that was streamed live.
RECORDED_SOURCE = "exotune recording"
#: The ``source`` of an exported trial that was imported from a file that is not simulated.
IMPORTED_SOURCE = "imported file"
SIMULATED_SOURCE = "simulated"
THRESHOLD_UNIT: dict[ICF, str] = {
    ICF.MHF_ANGLE: "deg",
    ICF.MHF_MINUS_HS: "deg",
    ICF.THR_VELOCITY: "deg/s",
}
_SET_COLUMNS = ("detected", "missed", "false_switches", "accuracy_pct", "mean_delay_s")
COHORT_COLUMNS: tuple[str, ...] = (
    "subject",
    "exo_model",
    "transition",
    "threshold_unit",
    "sessions",
    "trials",
    "labelled_trials",
    "gt_transitions",
    "default_threshold",
    "approved_version",
    "approved_at",
    "approved_threshold",
    *(f"default_{name}" for name in _SET_COLUMNS),
    *(f"approved_{name}" for name in _SET_COLUMNS),
    "skipped_trials",
    # Appended (issue 20), so the columns before keep their places: what the user feels beside
    # the accuracies, the subject's time in a wrong mode over its labelled trials (every row).
    "default_wrong_mode_s",
    "approved_wrong_mode_s",
)


@dataclass(frozen=True)
class TrialFile:
    """An exported trial: the file name to offer and its content."""

    filename: str
    content: bytes


def _session_number(session: Session, visit: VisitSessionRow) -> int:
    """The session's position among its subject's sessions (1-based, by id), as the zip has it."""
    before = session.scalar(
        select(func.count())
        .select_from(VisitSessionRow)
        .where(VisitSessionRow.subject_id == visit.subject_id, VisitSessionRow.id <= visit.id)
    )
    return int(before or 0)


def export_source(trial: TrialRow) -> str:
    """The exported ``source``: simulated, imported file, or exotune recording.

    An imported file's own ``source`` is free text (it may name a person or a clinic), so it
    is not copied; only whether the data was simulated survives, which must never be lost.
    """
    if trial.status != "imported":
        return RECORDED_SOURCE
    source = str((trial.file_metadata or {}).get("source", ""))
    return SIMULATED_SOURCE if source.strip().lower() == SIMULATED_SOURCE else IMPORTED_SOURCE


def stored_trial(session: Session, *, trial: TrialRow, subject: SubjectRow) -> Trial:
    """The core Trial of a stored trial: samples, GT modes from its labels, its device FSM modes.

    Only pseudonymous metadata goes in: subject code, exo_model, sample_rate_hz, the leg
    and source of its file (if imported), and what a mapping's import said of it
    (``leg_as_recorded: unknown``, ``grf_unit``). 409 when chunks are missing or it has no samples.
    """
    require_every_chunk(session, trial=trial, what="export")
    samples = load_samples(session, trial=trial)
    if len(samples["time_s"]) < 2 or trial.sample_rate_hz is None:
        raise ConflictError(f"Trial {trial.id} has no samples yet to export.")
    file_metadata = trial.file_metadata or {}
    metadata = {
        "subject": subject.code,
        "exo_model": subject.exo_model,
        "sample_rate_hz": repr(trial.sample_rate_hz),
    }
    if file_metadata.get("leg") in ("left", "right"):
        metadata["leg"] = str(file_metadata["leg"])
    # What the import's transforms said of the file: a side not known, the GRF's unit.
    if file_metadata.get("leg_as_recorded") == "unknown":
        metadata["leg_as_recorded"] = "unknown"
    if file_metadata.get("grf_unit") in ("N", "raw", "flag"):
        metadata["grf_unit"] = str(file_metadata["grf_unit"])
    metadata["source"] = export_source(trial)
    # Where the dashboard and the report count the trial's times from (its start, for a live
    # trial); importing the file back keeps it (trial_rows.time_origin_s).
    origin = time_origin_s(trial, float(samples["time_s"][0]))
    if origin is not None:
        metadata[TIME_ORIGIN_KEY] = repr(origin)
    # A live trial's times step at chunk boundaries (each chunk's t0 is the device clock at
    # its first sample): the file says how irregular it is, so it imports back as it is.
    needed = needed_tolerance(samples["time_s"])
    if needed > SAMPLE_RATE_TOLERANCE:
        widened = math.ceil(needed * 1000) / 1000 + 0.001
        metadata["sample_rate_tolerance"] = f"{min(widened, MAX_SAMPLE_RATE_TOLERANCE):g}"
    labels = active_labels(session, trial_id=trial.id)
    core = core_trial(samples, labels, metadata=metadata, name=f"trial {trial.id}")
    fsm = samples.get("fsm_mode")
    return replace(
        core,
        mode=core.mode if labels else None,
        fsm_mode=None if fsm is None else np.nan_to_num(fsm, nan=-1).astype(np.int8),
    )


def export_trial(session: Session, *, trial_id: int, file_format: str) -> TrialFile:
    """One trial as an exotune trial CSV (``csv``) or Parquet (``parquet``) file."""
    trial = get_trial(session, trial_id=trial_id)
    visit = session.get_one(VisitSessionRow, trial.session_id)
    subject = session.get_one(SubjectRow, visit.subject_id)
    # The code names the file and fills the subject line: one stored before codes were
    # checked (a line break, "../", "=…") is refused with the way out, never written.
    code = exportable_code(subject.code, subject_id=subject.id)
    core = stored_trial(session, trial=trial, subject=subject)
    session_n = _session_number(session, visit)
    stem = f"{code}_{trial_key(session_n, trial.number)}"
    if file_format == "csv":
        return TrialFile(f"{stem}.csv", format_trial(core).encode("utf-8"))
    if file_format == "parquet":
        extra = {
            "session": str(session_n),
            "trial": str(trial.number),
            "status": trial.status,
            "exported_at": iso(utcnow()) or "",
            "exotune_version": __version__,
        }
        return TrialFile(f"{stem}.parquet", trial_to_parquet(core, extra))
    raise InvalidInputError(f"Unknown export format {file_format!r}: csv or parquet.")


def subject_trial_files(session: Session, *, code: str, file_format: str) -> list[TrialFile]:
    """Every trial of a subject with samples, as files (trials without samples are skipped)."""
    subject = session.scalar(select(SubjectRow).where(SubjectRow.code == code))
    if subject is None:
        raise NotFoundError(f"There is no subject with the code {code!r}.")
    trial_ids = session.scalars(
        select(TrialRow.id)
        .join(VisitSessionRow, VisitSessionRow.id == TrialRow.session_id)
        .where(VisitSessionRow.subject_id == subject.id)
        .order_by(VisitSessionRow.id, TrialRow.number)
    )
    out = []
    for trial_id in list(trial_ids):
        chunks = (
            select(func.count())
            .select_from(SampleChunkRow)
            .where(SampleChunkRow.trial_id == trial_id)
        )
        if not session.scalar(chunks):
            continue
        out.append(export_trial(session, trial_id=trial_id, file_format=file_format))
    return out


# -- the cohort ------------------------------------------------------------------------


def _number(value: float | int | None) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    return repr(value)


def _set_cells(report: AccuracyReport | None, transition: Transition) -> dict[str, str]:
    """Detected (TP), missed (FN), false switches into the target (FP), accuracy, delay."""
    if report is None:
        return dict.fromkeys(_SET_COLUMNS, "")
    detections = [d for t in report.trials for d in t.detections if d.transition is transition]
    delays = [d.delay_s for d in detections if d.detected and d.delay_s is not None]
    false = sum(
        1
        for t in report.trials
        for f in t.false_switches
        if Transition.between(f.source, f.target) is transition
    )
    counts = report.counts()[transition]
    return {
        "detected": str(counts.correct),
        "missed": str(counts.total - counts.correct),
        "false_switches": str(false),
        "accuracy_pct": _number(counts.accuracy),
        "mean_delay_s": _number(float(np.mean(delays)) if delays else None),
    }


def _evaluate(subject: SubjectRow, trials: list[Trial], thresholds: ThresholdSet) -> AccuracyReport:
    try:
        return evaluate(trials, thresholds)
    except ValueError as exc:
        raise InvalidInputError(
            f"The trials of subject {subject.code} cannot be evaluated: {exc}."
        ) from None


def _evaluable(
    trials: list[Trial], sets: list[ThresholdSet | None]
) -> tuple[list[Trial], list[str]]:
    """The trials every set evaluates, and why each other one is left out.

    One trial that cannot be evaluated (a GRF that never rises, imported before the import
    checked it) must not take the whole cohort with it: it is left out of the subject's
    counts and accuracies, and ``skipped_trials`` says why. Trials are tried one by one only
    when the subject's trials together fail.
    """
    chosen = [t for t in sets if t is not None]
    try:
        for thresholds in chosen:
            evaluate(trials, thresholds)
    except ValueError:
        pass
    else:
        return trials, []
    kept, reasons = [], []
    for trial in trials:
        try:
            for thresholds in chosen:
                evaluate([trial], thresholds)
        except ValueError as exc:
            reasons.append(str(exc))
        else:
            kept.append(trial)
    return kept, reasons


def _subject_rows(session: Session, subject: SubjectRow) -> list[dict[str, str]]:
    sessions_n = session.scalar(
        select(func.count())
        .select_from(VisitSessionRow)
        .where(VisitSessionRow.subject_id == subject.id)
    )
    trials_n = session.scalar(
        select(func.count())
        .select_from(TrialRow)
        .join(VisitSessionRow, VisitSessionRow.id == TrialRow.session_id)
        .where(VisitSessionRow.subject_id == subject.id)
    )
    default: ThresholdSet | None = None
    if subject.exo_model in EXO_MODELS:
        default, _ = thresholds_for(session, subject=subject, threshold_set_id=None)
    row = approved_set(session, subject_id=subject.id)
    approved: ThresholdSet | None = None
    if row is not None:
        approved, _ = thresholds_for(session, subject=subject, threshold_set_id=row.id)
    labelled, skipped = _evaluable(
        [core for _, core in subject_trials(session, subject=subject)], [default, approved]
    )
    default_report = (
        _evaluate(subject, labelled, default) if labelled and default is not None else None
    )
    approved_report = (
        _evaluate(subject, labelled, approved) if labelled and approved is not None else None
    )
    gt_counts = Counter(
        gt.transition
        for core in labelled
        if core.mode is not None  # always: subject_trials gives labelled trials
        for gt in gt_transitions(core.mode, core.time_s)
    )
    out = []
    for transition in TRANSITIONS:
        cells: dict[str, str] = {
            "subject": subject.code,
            "exo_model": subject.exo_model,
            "transition": transition.value,
            "threshold_unit": THRESHOLD_UNIT[ICF_OF[transition]],
            "sessions": str(sessions_n or 0),
            "trials": str(trials_n or 0),
            "labelled_trials": str(len(labelled)),
            "gt_transitions": str(gt_counts[transition]),
            "default_threshold": "" if default is None else _number(default[transition]),
            "approved_version": "" if row is None else str(row.version),
            "approved_at": "" if row is None else iso(row.decided_at) or "",
            "approved_threshold": "" if approved is None else _number(approved[transition]),
        }
        for prefix, report in (("default", default_report), ("approved", approved_report)):
            cells |= {f"{prefix}_{k}": v for k, v in _set_cells(report, transition).items()}
        cells["skipped_trials"] = "; ".join(skipped)
        for prefix, report in (("default", default_report), ("approved", approved_report)):
            cells[f"{prefix}_wrong_mode_s"] = "" if report is None else _number(report.wrong_mode_s)
        out.append(cells)
    return out


def cohort_csv(session: Session) -> str:
    """Every subject × transition as one tidy CSV: counts, thresholds and accuracies.

    Every cell goes through :func:`~.codes.spreadsheet_cell`: a subject code stored before
    codes were checked may start with ``=`` (numbers are left as they are).
    """
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=COHORT_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for subject in session.scalars(select(SubjectRow).order_by(SubjectRow.code)):
        for row in _subject_rows(session, subject):
            writer.writerow({name: spreadsheet_cell(cell) for name, cell in row.items()})
    return buffer.getvalue()
