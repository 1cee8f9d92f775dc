"""Import a subject zip written by ``exotune export`` (``exotune import``), all or nothing.

Nothing in the zip is trusted: its manifest's SHA-256s are checksums that anyone can
recompute, not a signature (docs/export.md). Refused before anything is written: a file
whose SHA-256 differs from the manifest's, a missing or unlisted file, an unknown format
version, a field that breaks the rules of ``archive_documents`` (the API's own, where it
has them: subject codes and device serials with ``CODE_PATTERN``), a subject code already
taken, a reference to a trial or job the zip does not have, a threshold document that a
proposal through the API would be refused for, a chunk whose decoded values do not match
its ``content_hash``.

**Threshold sets arrive proposed**, whatever status the zip gives them (``archive_sets``):
no device gets the imported subject's thresholds until a clinician here approves a set.

Attribution: users are matched by email and devices by serial; nothing is created for
the ones this database does not know. A nullable user column then stays null and a
session's device stays null; the original emails and serials are kept in the
``subject.imported`` audit entry (``unmatched_users`` / ``unmatched_devices``), next to
the manifest's hash. A session's creator is required (NOT NULL): when that email has no
account here the import is refused unless ``as_user`` is given, who is then recorded as
the creator (and the original email in the audit entry). An import never starts work nor
binds a device: jobs that were queued or running when exported are imported as cancelled,
sessions that had not ended are imported ended (at the import), their recording trials
stopped. The label edit snapshots are kept, their ``trial_id`` changed to the trial's id
here. The source's audit entries stay in the zip (``audit.json``): this chain gets the
``subject.imported`` and ``threshold_set.imported`` entries, so it keeps verifying.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from sqlalchemy import select
from sqlalchemy.exc import DataError, IntegrityError
from sqlalchemy.orm import Session

from ..db.base import utcnow
from ..db.models import (
    BoObservationRow,
    DeviceRow,
    LabelEditRow,
    LabelRow,
    SubjectRow,
    TrialRow,
    TuningJobRow,
    UserRow,
    VisitSessionRow,
)
from ..errors import ConflictError, InvalidInputError
from . import audit
from .archive import FORMAT_VERSION, MANIFEST, chunk_path, trial_key
from .archive_documents import (
    ChunkDoc,
    JobDoc,
    LabelDoc,
    SessionDoc,
    SubjectDoc,
    TrialDoc,
    read_documents,
)
from .archive_sets import import_sets
from .archive_signature import SIGNATURE, SignatureCheck, check_signature
from .chunk_store import NewChunk, check_content_hash, insert_chunks
from .codes import shown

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
    proposed_versions: list[int]  # every threshold set, proposed here
    sessions_ended: list[int]  # sessions (by position) open in the zip, ended by the import
    signature: SignatureCheck


def read_archive(
    data: bytes, *, trusted_key: Ed25519PublicKey | None = None
) -> tuple[dict[str, Any], dict[str, bytes], str, SignatureCheck]:
    """The manifest, the checked files, the manifest's SHA-256 and what its signature shows
    (InvalidInputError when the zip is not whole, or not signed with ``trusted_key``)."""
    try:
        archive = zipfile.ZipFile(io.BytesIO(data))
        files = {info.filename: archive.read(info) for info in archive.infolist()}
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError) as exc:
        raise InvalidInputError(f"The file is not a readable zip archive ({exc}).") from None
    if MANIFEST not in files:
        raise InvalidInputError("The zip has no manifest.json: it is not an exotune export.")
    raw = files.pop(MANIFEST)
    signature = check_signature(raw, files.pop(SIGNATURE, None), trusted_key)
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
    return manifest, files, hashlib.sha256(raw).hexdigest(), signature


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


def _chunk(trial_id: int, meta: ChunkDoc, payload: bytes, where: str) -> NewChunk:
    chunk = NewChunk(
        trial_id=trial_id,
        seq=meta.seq,
        t0_s=meta.t0_s,
        sample_rate_hz=meta.sample_rate_hz,
        n_samples=meta.n_samples,
        columns=list(meta.columns),
        payload=payload,
        content_hash=meta.content_hash,
        received_at=meta.received_at,
    )
    return check_content_hash(chunk, where=where)


@dataclass
class _Stored:
    """What the sessions became here."""

    trial_ids: dict[tuple[int, int], int] = field(default_factory=dict)
    trials: int = 0
    chunks: int = 0
    ended: list[int] = field(default_factory=list)  # sessions open in the zip, ended here
    unmatched_devices: set[str] = field(default_factory=set)


def _trial(session: Session, visit: VisitSessionRow, doc: TrialDoc, now: datetime) -> TrialRow:
    status, stopped_at = doc.status, doc.stopped_at
    if status == "recording":  # its device records into it no more: it is stopped here
        status, stopped_at = "stopped", stopped_at or now
    trial = TrialRow(
        session_id=visit.id,
        number=doc.number,
        status=status,
        # an imported trial's name used to be its file's name (older bundles): dropped
        name=None if doc.status == "imported" else doc.name,
        sample_rate_hz=doc.sample_rate_hz,
        file_metadata=dict(doc.file_metadata),
        label_revision=doc.label_revision,
        started_at=doc.started_at,
        stopped_at=stopped_at,
    )
    session.add(trial)
    session.flush()
    return trial


def _sessions(
    session: Session,
    subject: SubjectRow,
    docs: list[SessionDoc],
    files: dict[str, bytes],
    people: _People,
) -> _Stored:
    devices = dict(session.execute(select(DeviceRow.serial, DeviceRow.id)).all())
    stored, now = _Stored(), utcnow()
    for doc in docs:
        serial = doc.device_serial
        if serial is not None and serial not in devices:
            stored.unmatched_devices.add(serial)
        if doc.ended_at is None:
            stored.ended.append(doc.n)
        visit = VisitSessionRow(
            subject_id=subject.id,
            device_id=devices.get(serial) if serial is not None else None,
            created_by=people.required(doc.created_by, f"session {doc.n}"),
            started_at=doc.started_at,
            ended_at=doc.ended_at or now,
        )
        session.add(visit)
        session.flush()
        for t in doc.trials:
            trial = _trial(session, visit, t, now)
            stored.trial_ids[(doc.n, t.number)] = trial.id
            chunks = []
            for meta in t.chunks:
                path = chunk_path(doc.n, t.number, meta.seq)
                if path not in files:
                    raise InvalidInputError(f"The export has no {path}.")
                chunks.append(_chunk(trial.id, meta, files[path], path))
            insert_chunks(session.connection(), chunks)
            stored.trials, stored.chunks = stored.trials + 1, stored.chunks + len(t.chunks)
    return stored


def _here(snapshot: dict[str, Any] | None, trial_id: int) -> dict[str, Any] | None:
    """A label snapshot of the source, naming the trial by its id in this database."""
    if snapshot is None or "trial_id" not in snapshot:
        return snapshot
    return snapshot | {"trial_id": trial_id}


def _trial_id(trial_ids: dict[str, int], key: str, where: str) -> int:
    if key not in trial_ids:
        raise InvalidInputError(f"{where} names trial {shown(key)}, which is not in sessions.json.")
    return trial_ids[key]


def _labels(
    session: Session, docs: list[LabelDoc], trial_ids: dict[str, int], people: _People
) -> int:
    edits = 0
    for n, doc in enumerate(docs):
        label = LabelRow(
            trial_id=_trial_id(trial_ids, trial_key(doc.session, doc.trial), f"labels.json, [{n}]"),
            client_id=doc.client_id,
            mode=doc.mode.value,
            pressed_t_s=doc.pressed_t_s,
            latency_correction_s=doc.latency_correction_s,
            t_s=doc.t_s,
            created_by=people.id_of(doc.created_by),
            created_at=doc.created_at,
            deleted_at=doc.deleted_at,
        )
        session.add(label)
        session.flush()
        for edit in doc.history:
            session.add(
                LabelEditRow(
                    label_id=label.id,
                    actor_id=people.id_of(edit.by),
                    at=edit.at,
                    before=_here(edit.before, label.trial_id),
                    after=_here(edit.after, label.trial_id),
                )
            )
            edits += 1
    return edits


def _job_row(
    subject: SubjectRow, doc: JobDoc, trial_ids: dict[str, int], people: _People
) -> TuningJobRow:
    where = f"tuning_jobs.json, job {doc.n}"
    params = dict(doc.params)
    for name in ("train_trial_ids", "eval_trial_ids"):
        if params.get(name):
            params[name] = [_trial_id(trial_ids, key, where) for key in params[name]]
    revisions = {
        str(_trial_id(trial_ids, key, where)): rev for key, rev in doc.label_revisions.items()
    }
    status, error = doc.status, doc.error
    if status in ("queued", "running"):
        error = f"was {status} when exported; an imported job is not resumed"
        status = "cancelled"
    return TuningJobRow(
        subject_id=subject.id,
        method=doc.method,
        pair=doc.pair,
        params=params,
        status=status,
        progress=doc.progress,
        result=doc.result,
        error=error,
        label_revisions=revisions,
        stale=doc.stale,
        created_by=people.id_of(doc.created_by),
        created_at=doc.created_at,
        started_at=doc.started_at,
        heartbeat_at=doc.heartbeat_at,
        finished_at=doc.finished_at,
    )


def _jobs(
    session: Session,
    subject: SubjectRow,
    docs: list[JobDoc],
    trial_ids: dict[str, int],
    people: _People,
) -> dict[int, int]:
    ids: dict[int, int] = {}
    for doc in docs:
        job = _job_row(subject, doc, trial_ids, people)
        session.add(job)
        session.flush()
        ids[doc.n] = job.id
        session.add_all(BoObservationRow(job_id=job.id, **o.model_dump()) for o in doc.observations)
    return ids


def _manifest_text(manifest: dict[str, Any], key: str) -> str | None:
    """A short text of the manifest for the audit entry (it is not checked otherwise)."""
    value = manifest.get(key)
    return shown(value, 80) if isinstance(value, str) else None


def _new_subject(session: Session, doc: SubjectDoc) -> SubjectRow:
    exists = ConflictError(
        f"A subject with the code {doc.code!r} exists already; "
        "an import never merges into an existing subject."
    )
    if session.scalar(select(SubjectRow.id).where(SubjectRow.code == doc.code)) is not None:
        raise exists
    subject = SubjectRow(**doc.model_dump())
    session.add(subject)
    try:
        session.flush()
    except IntegrityError:  # a concurrent import of the same zip took the code first
        raise exists from None
    return subject


def import_subject(
    session: Session,
    *,
    data: bytes,
    as_user: UserRow | None = None,
    trusted_key: Ed25519PublicKey | None = None,
) -> ImportResult:
    """Create the exported subject and everything of it (in the caller's transaction)."""
    manifest, files, manifest_sha256, signature = read_archive(data, trusted_key=trusted_key)
    docs = read_documents(files)
    people = _People(session, as_user)
    try:
        subject = _new_subject(session, docs.subject)
        stored = _sessions(session, subject, docs.sessions, files, people)
        trial_ids = {trial_key(*key): trial_id for key, trial_id in stored.trial_ids.items()}
        n_edits = _labels(session, docs.labels, trial_ids, people)
        job_ids = _jobs(session, subject, docs.jobs, trial_ids, people)
        proposed = import_sets(
            session,
            subject=subject,
            docs=docs.sets,
            job_ids=job_ids,
            importer=as_user,
            manifest_sha256=manifest_sha256,
        )
    except (IntegrityError, DataError) as exc:  # what the checks above did not foresee
        reason = str(exc.orig).strip().splitlines()[0] if exc.orig else exc.__class__.__name__
        raise InvalidInputError(f"The export breaks a rule of this database ({reason}).") from None
    counts = {
        "sessions": len(docs.sessions),
        "trials": stored.trials,
        "chunks": stored.chunks,
        "labels": len(docs.labels),
        "label_edits": n_edits,
        "threshold_sets": len(docs.sets),
        "tuning_jobs": len(docs.jobs),
    }
    result = ImportResult(
        subject.id,
        subject.code,
        counts,
        manifest_sha256,
        sorted(people.unmatched),
        sorted(stored.unmatched_devices),
        proposed,
        stored.ended,
        signature,
    )
    audit.record(
        session,
        actor=audit.actor_of(user=as_user),
        action="subject.imported",
        entity_type="subject",
        entity_id=subject.id,
        after={
            "code": subject.code,
            "manifest_sha256": manifest_sha256,
            "exported_at": _manifest_text(manifest, "created_at"),
            "exotune_version": _manifest_text(manifest, "exotune_version"),
            "counts": counts,
            "unmatched_users": result.unmatched_users,
            "unmatched_devices": result.unmatched_devices,
            "session_creators_attributed": dict.fromkeys(sorted(people.attributed), as_user.email)
            if as_user is not None
            else {},
            "threshold_sets_proposed": proposed,
            "sessions_ended": stored.ended,
            "signature": signature.as_dict(),
        },
    )
    return result
