"""Import a subject zip written by ``exotune export`` (``exotune import``), all or nothing.

Refused before anything is written: a file whose SHA-256 differs from the manifest's, a
missing or unlisted file, an unknown format version, a subject code already taken, a
chunk whose decoded values do not match its ``content_hash``.

Attribution: users are matched by email and devices by serial; nothing is created for
the ones this database does not know. A nullable user column then stays null and a
session's device stays null; the original emails and serials are kept in the
``subject.imported`` audit entry (``unmatched_users`` / ``unmatched_devices``), next to
the manifest's hash. A session's creator is required (NOT NULL): when that email has no
account here the import is refused unless ``as_user`` is given, who is then recorded as
the creator (and the original email in the audit entry). Jobs that were queued or running
when exported are imported as cancelled: an import never starts work. The label edit
snapshots are kept, their ``trial_id`` changed to the trial's id here. The source's audit
entries stay in the zip (``audit.json``): this chain gets the one ``subject.imported``
entry, so it keeps verifying.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from ..db.models import (
    BoObservationRow,
    DeviceRow,
    LabelEditRow,
    LabelRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
    TuningJobRow,
    UserRow,
    VisitSessionRow,
)
from ..errors import ConflictError, InvalidInputError
from . import audit
from .archive import FORMAT_VERSION, MANIFEST, chunk_path, trial_key
from .chunk_store import NewChunk, check_content_hash, insert_chunks

DOCUMENTS = ("subject.json", "sessions.json", "labels.json", "threshold_sets.json",
             "tuning_jobs.json", "audit.json")  # fmt: skip


@dataclass(frozen=True)
class ImportResult:
    """What an import created."""

    subject_id: int
    code: str
    counts: dict[str, int]
    manifest_sha256: str
    unmatched_users: list[str]
    unmatched_devices: list[str]


def _time(text: str | None) -> datetime | None:
    return None if text is None else datetime.fromisoformat(text)


def read_archive(data: bytes) -> tuple[dict[str, Any], dict[str, bytes], str]:
    """The manifest, the checked files and the manifest's SHA-256 (InvalidInputError if not)."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        files = {info.filename: archive.read(info) for info in archive.infolist()}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError) as exc:
        raise InvalidInputError(f"The file is not a readable zip archive ({exc}).") from None
    if MANIFEST not in files:
        raise InvalidInputError("The zip has no manifest.json: it is not an exotune export.")
    raw = files.pop(MANIFEST)
    try:
        manifest = json.loads(raw)
    except ValueError as exc:
        raise InvalidInputError(f"manifest.json is not valid JSON ({exc}).") from None
    if not isinstance(manifest, dict) or manifest.get("format") != "exotune-subject":
        raise InvalidInputError("manifest.json does not describe an exotune subject export.")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise InvalidInputError(
            f"The export has format version {version!r}; this exotune reads version "
            f"{FORMAT_VERSION} only."
        )
    sums = manifest.get("sha256") or {}
    missing = sorted(set(sums) - set(files))
    extra = sorted(set(files) - set(sums))
    if missing or extra:
        which = missing or extra
        kind = "missing from" if missing else "not listed in the manifest of"
        raise InvalidInputError(
            f"{which[0]} is {kind} the zip ({len(which)} such files): it is not a whole export."
        )
    for name in sorted(files):
        if hashlib.sha256(files[name]).hexdigest() != sums[name]:
            raise InvalidInputError(
                f"The checksum of {name} does not match the manifest: "
                "the file was changed or damaged after export."
            )
    absent = [name for name in DOCUMENTS if name not in files]
    if absent:
        raise InvalidInputError(f"The export has no {absent[0]}.")
    return manifest, files, hashlib.sha256(raw).hexdigest()


class _People:
    """Users by email; emails without an account here are collected, never created."""

    def __init__(self, session: Session, fallback: UserRow | None) -> None:
        self.ids: dict[str, int] = dict(session.execute(select(UserRow.email, UserRow.id)).all())
        self.fallback = fallback
        self.unmatched: set[str] = set()
        self.attributed: set[str] = set()  # required creators given to the fallback user

    def id_of(self, email: str | None) -> int | None:
        if email is None:
            return None
        if email not in self.ids:
            self.unmatched.add(email)
        return self.ids.get(email)

    def required(self, email: str | None, what: str) -> int:
        found = self.id_of(email)
        if found is not None:
            return found
        if self.fallback is None:
            raise InvalidInputError(
                f"The creator of {what} ({email}) has no account in this database: create it "
                "first (`exotune users create`) or pass --as EMAIL to attribute it to you."
            )
        self.attributed.add(str(email))
        return self.fallback.id


def _chunk(trial_id: int, meta: dict[str, Any], payload: bytes, where: str) -> NewChunk:
    chunk = NewChunk(
        trial_id=trial_id,
        seq=meta["seq"],
        t0_s=meta["t0_s"],
        sample_rate_hz=meta["sample_rate_hz"],
        n_samples=meta["n_samples"],
        columns=meta["columns"],
        payload=payload,
        content_hash=meta["content_hash"],
        received_at=_time(meta["received_at"]),
    )
    return check_content_hash(chunk, where=where)


def _sessions(
    session: Session,
    subject: SubjectRow,
    docs: list[dict[str, Any]],
    files: dict[str, bytes],
    people: _People,
    unmatched_devices: set[str],
) -> tuple[dict[tuple[int, int], int], int, int]:
    devices = dict(session.execute(select(DeviceRow.serial, DeviceRow.id)).all())
    trial_ids: dict[tuple[int, int], int] = {}
    n_trials = n_chunks = 0
    for doc in docs:
        serial = doc["device_serial"]
        if serial is not None and serial not in devices:
            unmatched_devices.add(serial)
        visit = VisitSessionRow(
            subject_id=subject.id,
            device_id=devices.get(serial) if serial is not None else None,
            created_by=people.required(doc["created_by"], f"session {doc['n']}"),
            started_at=_time(doc["started_at"]),
            ended_at=_time(doc["ended_at"]),
        )
        session.add(visit)
        session.flush()
        for t in doc["trials"]:
            trial = TrialRow(
                session_id=visit.id,
                number=t["number"],
                status=t["status"],
                # an imported trial's name used to be its file's name (older bundles): dropped
                name=None if t["status"] == "imported" else t["name"],
                sample_rate_hz=t["sample_rate_hz"],
                file_metadata=t["file_metadata"],
                label_revision=t["label_revision"],
                started_at=_time(t["started_at"]),
                stopped_at=_time(t["stopped_at"]),
            )
            session.add(trial)
            session.flush()
            trial_ids[(doc["n"], t["number"])] = trial.id
            chunks = []
            for meta in t["chunks"]:
                path = chunk_path(doc["n"], t["number"], meta["seq"])
                if path not in files:
                    raise InvalidInputError(f"The export has no {path}.")
                chunks.append(_chunk(trial.id, meta, files[path], path))
            insert_chunks(session.connection(), chunks)
            n_trials, n_chunks = n_trials + 1, n_chunks + len(t["chunks"])
    return trial_ids, n_trials, n_chunks


def _here(snapshot: dict[str, Any] | None, trial_id: int) -> dict[str, Any] | None:
    """A label snapshot of the source, naming the trial by its id in this database."""
    if snapshot is None or "trial_id" not in snapshot:
        return snapshot
    return snapshot | {"trial_id": trial_id}


def _labels(
    session: Session,
    docs: list[dict[str, Any]],
    trial_ids: dict[tuple[int, int], int],
    people: _People,
) -> int:
    edits = 0
    for doc in docs:
        label = LabelRow(
            trial_id=trial_ids[(doc["session"], doc["trial"])],
            client_id=doc["client_id"],
            mode=doc["mode"],
            pressed_t_s=doc["pressed_t_s"],
            latency_correction_s=doc["latency_correction_s"],
            t_s=doc["t_s"],
            created_by=people.id_of(doc["created_by"]),
            created_at=_time(doc["created_at"]),
            deleted_at=_time(doc["deleted_at"]),
        )
        session.add(label)
        session.flush()
        for edit in doc["history"]:
            session.add(
                LabelEditRow(
                    label_id=label.id,
                    actor_id=people.id_of(edit["by"]),
                    at=_time(edit["at"]),
                    before=_here(edit["before"], label.trial_id),
                    after=_here(edit["after"], label.trial_id),
                )
            )
            edits += 1
    return edits


def _jobs(
    session: Session,
    subject: SubjectRow,
    docs: list[dict[str, Any]],
    trial_ids: dict[tuple[int, int], int],
    people: _People,
) -> dict[int, int]:
    by_key = {trial_key(*key): trial_id for key, trial_id in trial_ids.items()}
    ids: dict[int, int] = {}
    for doc in docs:
        params = dict(doc["params"])
        for name in ("train_trial_ids", "eval_trial_ids"):
            if params.get(name):
                params[name] = [by_key[key] for key in params[name]]
        revisions = {str(by_key[key]): rev for key, rev in doc["label_revisions"].items()}
        status, error = doc["status"], doc["error"]
        if status in ("queued", "running"):
            error = f"was {status} when exported; an imported job is not resumed"
            status = "cancelled"
        job = TuningJobRow(
            subject_id=subject.id,
            method=doc["method"],
            pair=doc["pair"],
            params=params,
            status=status,
            progress=doc["progress"],
            result=doc["result"],
            error=error,
            label_revisions=revisions,
            stale=doc["stale"],
            created_by=people.id_of(doc["created_by"]),
            created_at=_time(doc["created_at"]),
            started_at=_time(doc["started_at"]),
            heartbeat_at=_time(doc["heartbeat_at"]),
            finished_at=_time(doc["finished_at"]),
        )
        session.add(job)
        session.flush()
        ids[doc["n"]] = job.id
        session.add_all(BoObservationRow(job_id=job.id, **o) for o in doc["observations"])
    return ids


def _threshold_sets(
    session: Session,
    subject: SubjectRow,
    docs: list[dict[str, Any]],
    job_ids: dict[int, int],
    people: _People,
) -> None:
    for doc in docs:
        job = doc["tuning_job"]
        session.add(
            ThresholdSetRow(
                subject_id=subject.id,
                version=doc["version"],
                status=doc["status"],
                document=doc["document"],
                source_method=doc["source_method"],
                tuning_job_id=None if job is None else job_ids[job["n"]],
                metrics=doc["metrics"],
                created_by=people.id_of(doc["created_by"]),
                created_at=_time(doc["created_at"]),
                decided_by=people.id_of(doc["decided_by"]),
                decided_at=_time(doc["decided_at"]),
                decision_meaning=doc["decision_meaning"],
            )
        )
    session.flush()


def import_subject(
    session: Session, *, data: bytes, as_user: UserRow | None = None
) -> ImportResult:
    """Create the exported subject and everything of it (in the caller's transaction)."""
    manifest, files, manifest_sha256 = read_archive(data)
    try:
        docs = {name: json.loads(files[name]) for name in DOCUMENTS}
    except ValueError as exc:
        raise InvalidInputError(
            f"A JSON document of the export is not valid JSON ({exc})."
        ) from None
    s = docs["subject.json"]
    if session.scalar(select(SubjectRow.id).where(SubjectRow.code == s["code"])) is not None:
        raise ConflictError(
            f"A subject with the code {s['code']!r} exists already; "
            "an import never merges into an existing subject."
        )
    people = _People(session, as_user)
    unmatched_devices: set[str] = set()
    try:
        subject = SubjectRow(
            code=s["code"],
            exo_model=s["exo_model"],
            height_cm=s["height_cm"],
            weight_kg=s["weight_kg"],
            notes=s["notes"],
            created_at=_time(s["created_at"]),
        )
        session.add(subject)
        session.flush()
        trial_ids, n_trials, n_chunks = _sessions(
            session, subject, docs["sessions.json"], files, people, unmatched_devices
        )
        n_edits = _labels(session, docs["labels.json"], trial_ids, people)
        job_ids = _jobs(session, subject, docs["tuning_jobs.json"], trial_ids, people)
        _threshold_sets(session, subject, docs["threshold_sets.json"], job_ids, people)
    except (KeyError, TypeError) as exc:
        raise InvalidInputError(f"The export's documents lack a field ({exc}).") from None
    counts = {
        "sessions": len(docs["sessions.json"]),
        "trials": n_trials,
        "chunks": n_chunks,
        "labels": len(docs["labels.json"]),
        "label_edits": n_edits,
        "threshold_sets": len(docs["threshold_sets.json"]),
        "tuning_jobs": len(docs["tuning_jobs.json"]),
    }
    result = ImportResult(
        subject.id,
        subject.code,
        counts,
        manifest_sha256,
        sorted(people.unmatched),
        sorted(unmatched_devices),
    )
    audit.record(
        session,
        actor=audit.actor_of(user=as_user) if as_user is not None else "system",
        action="subject.imported",
        entity_type="subject",
        entity_id=subject.id,
        after={
            "code": subject.code,
            "manifest_sha256": manifest_sha256,
            "exported_at": manifest.get("created_at"),
            "exotune_version": manifest.get("exotune_version"),
            "counts": counts,
            "unmatched_users": result.unmatched_users,
            "unmatched_devices": result.unmatched_devices,
            "session_creators_attributed": dict.fromkeys(sorted(people.attributed), as_user.email)
            if as_user is not None
            else {},
        },
    )
    return result
