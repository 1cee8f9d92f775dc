"""Export one subject as a portable zip (``exotune export``); the layout is in docs/cli.md.

Rows are written without database ids: a session is named by its position in the
subject's sessions (1-based, by id), a trial by its session and number, a label by its
trial and ``client_id``, a threshold set by its version, a job by its position (1-based,
by id). Users appear by email, devices by serial.

Samples are stored twice. ``trials/<s>-<t>.csv`` is the exotune trial file of the
decoded samples, for reading with any tool (no ``mode`` column: the ground truth is
``labels.json``). Import uses ``trials/<s>-<t>/chunk-<seq>.bin`` instead, the stored
chunk payload byte for byte: the float32 columns survive ``repr`` in the CSV, but a
sample's time there is ``t0 + i/rate + offset`` in float64, from which the float32
``time_offset_s`` of an imported file cannot always be recovered exactly. Each chunk's
``content_hash`` is checked again on import.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import or_, select
from sqlalchemy.orm import Session

from ... import __version__
from ...core.trial import Trial
from ...core.trialio import format_trial
from ..db.base import utcnow
from ..db.models import (
    AuditEventRow,
    BoObservationRow,
    DeviceRow,
    LabelEditRow,
    LabelRow,
    SampleChunkRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
    TuningJobRow,
    UserRow,
    VisitSessionRow,
)
from ..errors import NotFoundError
from .archive_signature import SIGNATURE, sign_manifest
from .codes import exportable_code, spreadsheet_line
from .samples import load_samples
from .signing import SigningKey

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
AUDIT_NOTE = (
    "audit.json is an excerpt of the source's audit chain (the entries about this subject, "
    "its sessions, trials, labels, threshold sets and jobs, with their hashes); entries of "
    "other subjects lie between them, so the excerpt cannot be chain-verified on its own: "
    "verify it against the source database with `exotune audit verify`."
)


def iso(at: datetime | None) -> str | None:
    """A time as ISO 8601 text (UTC), or None."""
    return None if at is None else at.isoformat()


def _dumps(value: Any) -> bytes:
    return (json.dumps(value, indent=1, sort_keys=True, ensure_ascii=False) + "\n").encode()


def chunk_path(session_n: int, number: int, seq: int) -> str:
    """Where a chunk's payload lies in the zip."""
    return f"trials/{session_n}-{number}/chunk-{seq}.bin"


def _subject(session: Session, code: str) -> SubjectRow:
    subject = session.scalar(select(SubjectRow).where(SubjectRow.code == code))
    if subject is None:
        raise NotFoundError(f"There is no subject with the code {code!r}.")
    exportable_code(subject.code, subject_id=subject.id)  # no import would take it
    return subject


def _emails(session: Session) -> dict[int | None, str | None]:
    out: dict[int | None, str | None] = {None: None}
    out.update(dict(session.execute(select(UserRow.id, UserRow.email)).all()))
    return out


def _trial_csv(session: Session, trial: TrialRow, code: str) -> bytes:
    samples = load_samples(session, trial=trial)
    velocity = samples.get("thigh_velocity_deg_s")
    fsm = samples.get("fsm_mode")
    # Free text of the imported file (a note, a source) stays, neutralised for spreadsheets.
    metadata = {str(k): spreadsheet_line(str(v)) for k, v in (trial.file_metadata or {}).items()}
    metadata |= {"subject": code}
    if trial.sample_rate_hz is not None:
        metadata["sample_rate_hz"] = repr(trial.sample_rate_hz)
    core = Trial(
        time_s=samples["time_s"],
        thigh_angle_deg=samples["thigh_angle_deg"],
        grf=samples["grf"],
        thigh_velocity_deg_s=velocity
        if velocity is not None and np.isfinite(velocity).all()
        else None,
        fsm_mode=None if fsm is None else np.nan_to_num(fsm, nan=-1).astype(np.int8),
        metadata=metadata,
    )
    return format_trial(core).encode("utf-8")


def _sessions(
    session: Session,
    subject: SubjectRow,
    emails: dict[int | None, str | None],
    files: dict[str, bytes],
) -> tuple[list[dict[str, Any]], dict[int, tuple[int, int]], list[TrialRow]]:
    visits = list(
        session.scalars(
            select(VisitSessionRow)
            .where(VisitSessionRow.subject_id == subject.id)
            .order_by(VisitSessionRow.id)
        )
    )
    serials = dict(session.execute(select(DeviceRow.id, DeviceRow.serial)).all())
    out, trial_keys, trials = [], {}, []
    for n, visit in enumerate(visits, start=1):
        entry: dict[str, Any] = {
            "n": n,
            "device_serial": serials.get(visit.device_id) if visit.device_id else None,
            "created_by": emails.get(visit.created_by),
            "started_at": iso(visit.started_at),
            "ended_at": iso(visit.ended_at),
            "trials": [],
        }
        for trial in session.scalars(
            select(TrialRow).where(TrialRow.session_id == visit.id).order_by(TrialRow.number)
        ):
            chunks = list(
                session.scalars(
                    select(SampleChunkRow)
                    .where(SampleChunkRow.trial_id == trial.id)
                    .order_by(SampleChunkRow.seq)
                )
            )
            for chunk in chunks:
                files[chunk_path(n, trial.number, chunk.seq)] = chunk.payload
            csv = _trial_csv(session, trial, subject.code)
            files[f"trials/{trial_key(n, trial.number)}.csv"] = csv
            entry["trials"].append(
                {
                    "number": trial.number,
                    "status": trial.status,
                    "name": trial.name,
                    "sample_rate_hz": trial.sample_rate_hz,
                    "file_metadata": trial.file_metadata,
                    "label_revision": trial.label_revision,
                    "started_at": iso(trial.started_at),
                    "stopped_at": iso(trial.stopped_at),
                    "chunks": [
                        {
                            "seq": c.seq,
                            "t0_s": c.t0_s,
                            "sample_rate_hz": c.sample_rate_hz,
                            "n_samples": c.n_samples,
                            "columns": c.columns,
                            "content_hash": c.content_hash,
                            "received_at": iso(c.received_at),
                        }
                        for c in chunks
                    ],
                }
            )
            trial_keys[trial.id] = (n, trial.number)
            trials.append(trial)
        out.append(entry)
    return out, trial_keys, trials


def _labels(
    session: Session, trial_keys: dict[int, tuple[int, int]], emails: dict[int | None, str | None]
) -> tuple[list[dict[str, Any]], list[int]]:
    labels = list(
        session.scalars(
            select(LabelRow).where(LabelRow.trial_id.in_(list(trial_keys))).order_by(LabelRow.id)
        )
    )
    edits: dict[int, list[LabelEditRow]] = {}
    for edit in session.scalars(
        select(LabelEditRow)
        .where(LabelEditRow.label_id.in_([label.id for label in labels]))
        .order_by(LabelEditRow.id)
    ):
        edits.setdefault(edit.label_id, []).append(edit)
    out = []
    for label in labels:
        session_n, number = trial_keys[label.trial_id]
        out.append(
            {
                "session": session_n,
                "trial": number,
                "client_id": label.client_id,
                "mode": label.mode,
                "pressed_t_s": label.pressed_t_s,
                "latency_correction_s": label.latency_correction_s,
                "t_s": label.t_s,
                "created_by": emails.get(label.created_by),
                "created_at": iso(label.created_at),
                "deleted_at": iso(label.deleted_at),
                "history": [
                    {
                        "by": emails.get(edit.actor_id),
                        "at": iso(edit.at),
                        "before": edit.before,
                        "after": edit.after,
                    }
                    for edit in edits.get(label.id, [])
                ],
            }
        )
    return out, [label.id for label in labels]


def trial_key(session_n: int, number: int) -> str:
    """How the zip names a trial where the database had its id: ``"<session>-<number>"``."""
    return f"{session_n}-{number}"


def _job_trials(
    job: TuningJobRow, trial_keys: dict[int, tuple[int, int]]
) -> tuple[dict[str, Any], dict[str, Any]]:
    """The job's params and label revisions with trial ids replaced by trial keys."""
    params = dict(job.params)
    for name in ("train_trial_ids", "eval_trial_ids"):
        if params.get(name):
            params[name] = [trial_key(*trial_keys[i]) for i in params[name] if i in trial_keys]
    revisions = {
        trial_key(*trial_keys[int(i)]): revision
        for i, revision in (job.label_revisions or {}).items()
        if int(i) in trial_keys
    }
    return params, revisions


def _jobs(
    session: Session,
    subject: SubjectRow,
    emails: dict[int | None, str | None],
    trial_keys: dict[int, tuple[int, int]],
) -> tuple[list[dict[str, Any]], dict[int, int]]:
    jobs = list(
        session.scalars(
            select(TuningJobRow)
            .where(TuningJobRow.subject_id == subject.id)
            .order_by(TuningJobRow.id)
        )
    )
    out, numbers = [], {}
    for n, job in enumerate(jobs, start=1):
        numbers[job.id] = n
        params, revisions = _job_trials(job, trial_keys)
        observations = session.scalars(
            select(BoObservationRow)
            .where(BoObservationRow.job_id == job.id)
            .order_by(BoObservationRow.iteration)
        )
        out.append(
            {
                "n": n,
                "method": job.method,
                "pair": job.pair,
                "params": params,
                "status": job.status,
                "progress": job.progress,
                "result": job.result,
                "error": job.error,
                "label_revisions": revisions,
                "stale": job.stale,
                "created_by": emails.get(job.created_by),
                "created_at": iso(job.created_at),
                "started_at": iso(job.started_at),
                "heartbeat_at": iso(job.heartbeat_at),
                "finished_at": iso(job.finished_at),
                "observations": [
                    {
                        "iteration": o.iteration,
                        "x": o.x,
                        "y": o.y,
                        "source": o.source,
                        "pair": o.pair,
                    }
                    for o in observations
                ],
            }
        )
    return out, numbers


def _threshold_sets(
    session: Session,
    subject: SubjectRow,
    emails: dict[int | None, str | None],
    job_numbers: dict[int, int],
    jobs: list[dict[str, Any]],
) -> tuple[list[dict[str, Any]], list[int]]:
    rows = list(
        session.scalars(
            select(ThresholdSetRow)
            .where(ThresholdSetRow.subject_id == subject.id)
            .order_by(ThresholdSetRow.version)
        )
    )
    out = []
    for row in rows:
        job_n = job_numbers.get(row.tuning_job_id) if row.tuning_job_id else None
        job = jobs[job_n - 1] if job_n else None
        out.append(
            {
                "version": row.version,
                "status": row.status,
                "document": row.document,
                "source_method": row.source_method,
                "metrics": row.metrics,
                "created_by": emails.get(row.created_by),
                "created_at": iso(row.created_at),
                "decided_by": emails.get(row.decided_by),
                "decided_at": iso(row.decided_at),
                "decision_meaning": row.decision_meaning,
                "tuning_job": None
                if job is None
                else {k: job[k] for k in ("n", "method", "pair", "status", "finished_at")},
            }
        )
    return out, [row.id for row in rows]


def _audit(session: Session, entities: dict[str, list[int]]) -> list[dict[str, Any]]:
    conditions = [
        (AuditEventRow.entity_type == kind) & AuditEventRow.entity_id.in_([str(i) for i in ids])
        for kind, ids in entities.items()
        if ids
    ]
    events = session.scalars(
        select(AuditEventRow).where(or_(*conditions)).order_by(AuditEventRow.id)
    )
    return [
        {
            "at": iso(e.at),
            "actor": e.actor,
            "action": e.action,
            "entity_type": e.entity_type,
            "entity_id": e.entity_id,
            "before": e.before,
            "after": e.after,
            "prev_hash": e.prev_hash,
            "hash": e.hash,
        }
        for e in events
    ]


def export_subject(session: Session, *, code: str, key: SigningKey | None = None) -> bytes:
    """The zip of one subject: manifest, JSON documents, trial files and chunk payloads;
    with ``key``, ``manifest.sig`` too (services/archive_signature.py)."""
    subject = _subject(session, code)
    emails = _emails(session)
    files: dict[str, bytes] = {}
    sessions, trial_keys, trials = _sessions(session, subject, emails, files)
    labels, label_ids = _labels(session, trial_keys, emails)
    jobs, job_numbers = _jobs(session, subject, emails, trial_keys)
    sets, set_ids = _threshold_sets(session, subject, emails, job_numbers, jobs)
    visit_ids = list(
        session.scalars(select(VisitSessionRow.id).where(VisitSessionRow.subject_id == subject.id))
    )
    audit = _audit(
        session,
        {
            "subject": [subject.id],
            "session": visit_ids,
            "trial": [t.id for t in trials],
            "label": label_ids,
            "threshold_set": set_ids,
            "tuning_job": list(job_numbers),
        },
    )
    subject_doc = {
        "code": subject.code,
        "exo_model": subject.exo_model,
        "height_cm": subject.height_cm,
        "weight_kg": subject.weight_kg,
        "notes": subject.notes,
        "created_at": iso(subject.created_at),
    }
    files |= {
        "subject.json": _dumps(subject_doc),
        "sessions.json": _dumps(sessions),
        "labels.json": _dumps(labels),
        "threshold_sets.json": _dumps(sets),
        "tuning_jobs.json": _dumps(jobs),
        "audit.json": _dumps(audit),
    }
    manifest = {
        "format": "exotune-subject",
        "format_version": FORMAT_VERSION,
        "exotune_version": __version__,
        "created_at": iso(utcnow()),
        "subject": subject.code,
        "counts": {
            "sessions": len(sessions),
            "trials": len(trials),
            "chunks": sum(len(t["chunks"]) for s in sessions for t in s["trials"]),
            "labels": len(labels),
            "label_edits": sum(len(label["history"]) for label in labels),
            "threshold_sets": len(sets),
            "tuning_jobs": len(jobs),
            "audit_entries": len(audit),
        },
        "audit_excerpt": AUDIT_NOTE,
        "sha256": {name: hashlib.sha256(data).hexdigest() for name, data in sorted(files.items())},
    }
    raw_manifest = _dumps(manifest)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED) as archive:
        archive.writestr(MANIFEST, raw_manifest)
        if key is not None:
            archive.writestr(SIGNATURE, sign_manifest(raw_manifest, key))
        for name in sorted(files):
            archive.writestr(name, files[name])
    return buffer.getvalue()
