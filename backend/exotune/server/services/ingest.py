"""Device ingestion: store one chunk per (trial, seq), idempotently, decided by content hash."""

from __future__ import annotations

import math

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from ..db.base import utcnow
from ..db.models import Device, SampleChunk, Trial, VisitSession
from ..errors import ConflictError, ForbiddenError, InvalidInputError
from .chunks import ChunkData, check_chunk, encode_chunk, stored_columns
from .common import get_or_404

RATE_AGREEMENT = 1e-6  # relative: a device's clock rate does not change between chunks


def _trial_of_device(session: Session, *, device: Device, trial_id: int) -> Trial:
    trial = get_or_404(session, Trial, trial_id, "trial")
    device_id = session.scalar(
        select(VisitSession.device_id).where(VisitSession.id == trial.session_id)
    )
    if device_id != device.id:
        raise ForbiddenError(
            f"Trial {trial_id} belongs to a session of another device; "
            "a device writes only to trials of its own sessions."
        )
    return trial


def _stored(session: Session, trial_id: int, seq: int) -> SampleChunk | None:
    return session.scalar(
        select(SampleChunk).where(SampleChunk.trial_id == trial_id, SampleChunk.seq == seq)
    )


def _same_or_conflict(stored: SampleChunk, digest: str) -> SampleChunk:
    if stored.content_hash != digest:
        raise ConflictError(
            f"Chunk {stored.seq} of trial {stored.trial_id} is already stored with different "
            "samples; a seq is written once (re-send the same samples, or use a new seq)."
        )
    return stored


def store_chunk(
    session: Session, *, device: Device, trial_id: int, seq: int, chunk: ChunkData
) -> tuple[SampleChunk, bool]:
    """Store a chunk; return it and whether it is new (False: an identical re-send)."""
    trial = _trial_of_device(session, device=device, trial_id=trial_id)
    device.last_seen_at = utcnow()
    if seq < 0:
        raise InvalidInputError(f"seq must be 0 or more, not {seq}.")
    check_chunk(chunk)
    payload, digest = encode_chunk(
        chunk.columns, t0_s=chunk.t0_s, sample_rate_hz=chunk.sample_rate_hz
    )
    existing = _stored(session, trial.id, seq)
    if existing is not None:  # a re-send is answered even after the trial stopped
        return _same_or_conflict(existing, digest), False
    if trial.status != "recording":
        raise ConflictError(
            f"Trial {trial.id} is {trial.status}: it takes no new chunks "
            "(start a new trial to record more)."
        )
    if trial.sample_rate_hz is None:
        trial.sample_rate_hz = chunk.sample_rate_hz
    elif not math.isclose(chunk.sample_rate_hz, trial.sample_rate_hz, rel_tol=RATE_AGREEMENT):
        raise InvalidInputError(
            f"sample_rate_hz is {chunk.sample_rate_hz:g} but trial {trial.id} records at "
            f"{trial.sample_rate_hz:g} Hz (set by its first chunk)."
        )
    row = SampleChunk(
        trial_id=trial.id,
        seq=seq,
        t0_s=chunk.t0_s,
        sample_rate_hz=chunk.sample_rate_hz,
        n_samples=chunk.n_samples,
        columns=stored_columns(chunk.columns),
        payload=payload,
        content_hash=digest,
    )
    try:
        with session.begin_nested():
            session.add(row)
    except IntegrityError:  # a concurrent upload of the same seq committed first
        concurrent = _stored(session, trial.id, seq)
        if concurrent is None:
            raise
        return _same_or_conflict(concurrent, digest), False
    return row, True
