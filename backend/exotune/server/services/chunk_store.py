"""The one writer of the ``sample_chunks`` table: device uploads and both importers.

Every chunk is written by :func:`insert_chunks` (one prepared Core ``INSERT``) on the
caller's connection, in the caller's transaction: ingestion's own, which it commits
before answering (services/ingest.py), or the request's session for the importers
(``session.connection()``; they flush their trial first). What each caller checks
before it writes stays its own:

- A device's chunks (:func:`store_device_chunks`, a batch of a group commit, each decided
  as if alone; :func:`store_device_chunk`, one): the trial exists (404) and is of the
  device's session (``authz.require_own_trial``, 403). A seq stored already is a replay
  when its content hash is the same (answered, even after the trial stopped) and a
  conflict when not (409); a new seq needs a ``recording`` trial (409) whose rate it
  agrees with (422), near the trial's newest chunk in seq and in time (422). Each
  answered chunk touches the device's ``last_seen_at``.
- A trial file's chunks (services/trial_import.py): cut from a new ``imported`` trial,
  so no seq is stored already; ``NewChunk.encode`` compresses and hashes them.
- A subject archive's chunks (services/archive_import.py): stored as exported, after
  :func:`check_content_hash` proved that their values match their ``content_hash`` (422).

The content hash is always that of the decoded values (services/chunks.py).
"""

from __future__ import annotations

import functools
import math
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import datetime
from typing import Any, cast

import numpy as np
from sqlalchemy import Connection, Table, TextualSelect, bindparam, insert, select, text, update
from sqlalchemy.dialects import postgresql, sqlite

from .. import authz
from ..db.base import utcnow
from ..db.models import DeviceRow, SampleChunkRow, TrialRow, VisitSessionRow
from ..errors import (
    AppError,
    ConflictError,
    ForbiddenError,
    InvalidInputError,
    NotFoundError,
)
from .chunks import Array, EncodedChunk, content_hash, encode_chunk, stored_columns

RATE_AGREEMENT = 1e-6  # relative: a device's clock rate does not change between chunks
#: A new seq may run at most this far past the trial's newest one (a device's spool sends in
#: order; 10 000 chunks of 0.1 s are 17 min): one far seq (2³¹ − 1) would leave a gap that no
#: device ever fills, and the trial could never be evaluated or exported.
MAX_SEQ_AHEAD = 10_000
#: A chunk's t0 must lie within this of the trial's newest chunk (one time base per trial).
MAX_T0_GAP_S = 24 * 3600.0
#: |t0| at most this (s): epoch seconds up to the year 2286, or times from a trial's start.
MAX_ABS_T0_S = 1e10

_devices = cast(Table, DeviceRow.__table__)
_trials = cast(Table, TrialRow.__table__)
_sessions = cast(Table, VisitSessionRow.__table__)
_chunks = cast(Table, SampleChunkRow.__table__)

# The statements are built once: building one and computing its cache key per chunk was
# a tenth of the server's CPU time (ingestion is the hot path, docs/benchmarks.md).
_INSERT = insert(_chunks)
_KEY = (_chunks.c.trial_id, _chunks.c.seq)
_INSERT_NEW_PG = (
    postgresql.insert(_chunks).on_conflict_do_nothing(index_elements=_KEY).returning(_chunks.c.seq)
)
_INSERT_NEW_SQLITE = sqlite.insert(_chunks).on_conflict_do_nothing(index_elements=_KEY)


def _newest(column: Any) -> Any:
    """The value of ``column`` in the trial's highest seq (an index lookup, not a scan)."""
    return (
        select(column)
        .where(_chunks.c.trial_id == _trials.c.id)
        .order_by(_chunks.c.seq.desc())
        .limit(1)
        .correlate(_trials)
        .scalar_subquery()
    )


_TRIALS = (
    select(
        _trials.c.id,
        _trials.c.status,
        _trials.c.sample_rate_hz,
        _sessions.c.device_id,
        _newest(_chunks.c.seq).label("newest_seq"),
        _newest(_chunks.c.t0_s).label("newest_t0_s"),
    )
    .join(_sessions, _sessions.c.id == _trials.c.session_id)
    .where(_trials.c.id.in_(bindparam("trial_ids", expanding=True)))
)
_TOUCH_DEVICES = (
    update(_devices)
    .where(_devices.c.id.in_(bindparam("device_ids", expanding=True)))
    .values(last_seen_at=bindparam("now", type_=_devices.c.last_seen_at.type))
)
_STORED_COLUMNS = (
    _chunks.c.trial_id,
    _chunks.c.seq,
    _chunks.c.n_samples,
    _chunks.c.t0_s,
    _chunks.c.sample_rate_hz,
    _chunks.c.content_hash,
    _chunks.c.received_at,
)


@functools.lru_cache(maxsize=32)
def _stored_of(n_keys: int) -> TextualSelect:
    """The stored chunks among ``n_keys`` (trial, seq) keys: ``:t0, :s0, :t1, …``.

    A join to a VALUES list, which both databases run as one index lookup per key (a
    ``(trial_id, seq) IN (VALUES …)`` made SQLite scan the whole table). One statement per
    power of two (:func:`_stored` pads the keys), built and compiled once: a statement per
    batch size was compiled again and again (its cache key alone was a tenth of the
    writer's time).
    """
    keys = ", ".join(f"(:t{i}, :s{i})" for i in range(n_keys))
    names = ", ".join(f"c.{column.name}" for column in _STORED_COLUMNS)
    return text(
        f"SELECT {names} FROM (VALUES {keys}) AS k "
        f"JOIN {_chunks.name} AS c ON c.trial_id = k.column1 AND c.seq = k.column2"
    ).columns(*_STORED_COLUMNS)


_CLAIM_RATE = (
    update(_trials)
    .where(_trials.c.id == bindparam("trial_id"), _trials.c.sample_rate_hz.is_(None))
    .values(sample_rate_hz=bindparam("rate", type_=_trials.c.sample_rate_hz.type))
)
_TRIAL_RATE = select(_trials.c.sample_rate_hz).where(_trials.c.id == bindparam("trial_id"))


def _never(_device_id: int) -> bool:
    return False


@dataclass(frozen=True)
class NewChunk:
    """One row of ``sample_chunks`` to insert."""

    trial_id: int
    seq: int
    t0_s: float
    sample_rate_hz: float
    n_samples: int
    columns: list[str]
    payload: bytes
    content_hash: str
    received_at: datetime | None  # None only from an archive without it: NOT NULL refuses it
    thresholds_in_force: dict[str, Any] | None = None  # a device's report (migration 0013)

    @classmethod
    def encode(
        cls,
        arrays: Mapping[str, Array],
        *,
        trial_id: int,
        seq: int,
        t0_s: float,
        sample_rate_hz: float,
        received_at: datetime,
    ) -> NewChunk:
        """Compress and hash float32 columns of equal length into a chunk."""
        payload, digest = encode_chunk(arrays, t0_s=t0_s, sample_rate_hz=sample_rate_hz)
        n_samples = len(next(iter(arrays.values())))
        columns = stored_columns(arrays)
        return cls(
            trial_id, seq, t0_s, sample_rate_hz, n_samples, columns, payload, digest, received_at
        )

    def params(self) -> dict[str, Any]:
        """The INSERT's parameters."""
        return {
            "trial_id": self.trial_id,
            "seq": self.seq,
            "t0_s": self.t0_s,
            "sample_rate_hz": self.sample_rate_hz,
            "n_samples": self.n_samples,
            "columns": self.columns,
            "payload": self.payload,
            "content_hash": self.content_hash,
            "received_at": self.received_at,
            "thresholds_in_force": self.thresholds_in_force,
        }


def insert_chunks(conn: Connection, chunks: Sequence[NewChunk]) -> None:
    """Insert chunks in the caller's transaction (a stored (trial, seq) is an IntegrityError)."""
    if chunks:
        conn.execute(_INSERT, [chunk.params() for chunk in chunks])


@dataclass(frozen=True)
class StoredChunk:
    """What the device is told about a stored chunk (the fields of ``ChunkOut``)."""

    trial_id: int
    seq: int
    n_samples: int
    t0_s: float
    sample_rate_hz: float
    content_hash: str
    received_at: datetime


@dataclass(frozen=True)
class DeviceChunk:
    """One chunk a device sent: its trial and seq, checked and compressed (``EncodedChunk``)."""

    device_id: int
    trial_id: int
    seq: int
    encoded: EncodedChunk


#: How :func:`store_device_chunks` decides each chunk: stored (and whether it is new), or refused.
Decision = tuple[StoredChunk, bool] | AppError


@dataclass
class _TrialState:
    """What the rules need of a trial, kept up to date while a batch is decided."""

    status: str
    rate_hz: float | None
    owner_id: int | None
    newest: tuple[int, float] | None  # (seq, t0_s) of its highest seq


def store_device_chunk(
    conn: Connection, *, device_id: int, trial_id: int, seq: int, encoded: EncodedChunk
) -> tuple[StoredChunk, bool]:
    """Check and write a device's chunk; return it and whether it is new (False: a replay).

    Every refusal is raised before anything is written; the caller commits.
    """
    (decision,) = store_device_chunks(conn, [DeviceChunk(device_id, trial_id, seq, encoded)])
    if isinstance(decision, AppError):
        raise decision
    return decision


def store_device_chunks(
    conn: Connection,
    chunks: Sequence[DeviceChunk],
    *,
    seen: Callable[[int], bool] = _never,
    optimistic: bool = False,
) -> list[Decision]:
    """Check and write devices' chunks, deciding each one as if they came one after another.

    A refused chunk writes nothing and is returned as its ``AppError``; the others are
    stored. A few statements for the whole batch (its trials, its stored seqs, the trials'
    newest chunks; one multi-row INSERT; one touch of the devices), so a group commit
    costs a handful of round trips, not a dozen per chunk. The caller commits; an
    ``IntegrityError`` (another transaction stored one of the seqs meanwhile) means: roll
    back and decide the batch again. ``seen(device_id)``: the caller stamped that device's
    ``last_seen_at`` a moment ago (its devices are not touched again).

    ``optimistic``: first assume that none of the seqs is stored (a streaming device sends
    each seq once), skipping the look-up of stored seqs: a statement, and on PostgreSQL a
    round trip, per batch. The assumption only ever shortens the way to the same decisions:
    if every chunk would be new, the INSERT proves it (``ON CONFLICT DO NOTHING``; a seq
    stored after all raises ``StoredMeanwhile``: the caller rolls back and decides again,
    not optimistically); a chunk that would be refused, or the first of its trial (which
    claims the trial's rate), is decided the usual way, with the look-up, before anything
    is written.
    """
    if not chunks:
        return []
    trial_ids = sorted({c.trial_id for c in chunks})
    trials = _trial_states(conn, trial_ids)
    now = utcnow()
    if optimistic:
        first = _Batch(conn, {k: replace(v) for k, v in trials.items()}, {}, now, optimistic=True)
        try:
            decisions = [first.decide(chunk) for chunk in chunks]
        except _NeedsLookup:
            pass
        else:
            _insert_new(conn, first.new)
            _touch(conn, first, seen)
            return decisions
    keys = sorted({(c.trial_id, c.seq) for c in chunks if c.trial_id in trials})
    stored = _stored(conn, keys)
    batch = _Batch(conn, trials, stored, now)
    decisions = [batch.decide(chunk) for chunk in chunks]
    insert_chunks(conn, batch.new)
    _touch(conn, batch, seen)
    return decisions


class StoredMeanwhile(Exception):
    """A seq an optimistic batch took for new is stored: roll back, decide it with the look-up."""


def _insert_new(conn: Connection, chunks: Sequence[NewChunk]) -> None:
    """Insert chunks believed new; ``StoredMeanwhile`` when a seq is stored already.

    ``ON CONFLICT DO NOTHING`` rather than the unique key's error: a device re-sending its
    window after a reconnect is no error for the database's log.
    """
    if not chunks:
        return
    params = [chunk.params() for chunk in chunks]
    if conn.dialect.name == "postgresql":
        inserted = len(conn.execute(_INSERT_NEW_PG, params).all())
    else:
        inserted = conn.execute(_INSERT_NEW_SQLITE, params).rowcount
    if inserted < len(chunks):
        raise StoredMeanwhile


def _touch(conn: Connection, batch: _Batch, seen: Callable[[int], bool]) -> None:
    """Stamp ``last_seen_at`` of the batch's answered devices not ``seen`` a moment ago."""
    touched = sorted(d for d in batch.devices if not seen(d))
    if touched:
        conn.execute(_TOUCH_DEVICES, {"device_ids": touched, "now": batch.now})


def touched_devices(decisions: Sequence[Decision], chunks: Sequence[DeviceChunk]) -> set[int]:
    """The devices whose ``last_seen_at`` a batch stamps: those with an answered chunk."""
    return {
        chunk.device_id
        for chunk, decision in zip(chunks, decisions, strict=True)
        if not isinstance(decision, AppError)
    }


def _trial_states(conn: Connection, trial_ids: list[int]) -> dict[int, _TrialState]:
    """The batch's trials (one statement): status, rate, owner and newest chunk."""
    trials = {}
    for row in conn.execute(_TRIALS, {"trial_ids": trial_ids}):
        newest = None
        if row.newest_seq is not None:
            newest = (int(row.newest_seq), float(row.newest_t0_s))
        trials[int(row.id)] = _TrialState(row.status, row.sample_rate_hz, row.device_id, newest)
    return trials


def _stored(conn: Connection, keys: list[tuple[int, int]]) -> dict[tuple[int, int], StoredChunk]:
    """The chunks stored under some (trial, seq) keys (one statement)."""
    if not keys:
        return {}
    padded = keys + keys[-1:] * ((1 << (len(keys) - 1).bit_length()) - len(keys))
    params = {}
    for i, (trial_id, seq) in enumerate(padded):
        params[f"t{i}"], params[f"s{i}"] = trial_id, seq
    rows = conn.execute(_stored_of(len(padded)), params)
    return {(int(row.trial_id), int(row.seq)): StoredChunk(*row) for row in rows}


@dataclass
class _Batch:
    """A batch being decided: what is stored, including the chunks accepted so far."""

    conn: Connection
    trials: dict[int, _TrialState]
    stored: dict[tuple[int, int], StoredChunk]
    now: datetime
    #: The stored seqs were not looked up: a chunk these rules would refuse, or that would
    #: claim its trial's rate, raises ``_NeedsLookup`` instead (see store_device_chunks).
    optimistic: bool = False
    new: list[NewChunk] = field(default_factory=list)
    devices: set[int] = field(default_factory=set)

    def decide(self, chunk: DeviceChunk) -> Decision:
        try:
            return self._decide(chunk)
        except (NotFoundError, ForbiddenError) as exc:  # whatever is stored
            return exc
        except AppError as exc:
            if self.optimistic:  # a stored seq would be answered instead (200 or 409)
                raise _NeedsLookup from exc
            return exc

    def _decide(self, request: DeviceChunk) -> tuple[StoredChunk, bool]:
        trial_id, seq = request.trial_id, request.seq
        trial = self.trials.get(trial_id)
        if trial is None:
            raise NotFoundError(f"There is no trial with id {trial_id}.")
        authz.require_own_trial(
            trial_id=trial_id, owner_device_id=trial.owner_id, device_id=request.device_id
        )
        existing = self.stored.get((trial_id, seq))
        if existing is not None:  # a re-send is answered even after the trial stopped
            stored = _same_or_conflict(existing, request.encoded.content_hash)
            self.devices.add(request.device_id)
            return stored, False
        if trial.status != "recording":
            raise ConflictError(
                f"Trial {trial_id} is {trial.status}: it takes no new chunks "
                "(start a new trial to record more)."
            )
        chunk = request.encoded.chunk
        _check_place(trial_id, seq, chunk.t0_s, trial.newest)
        if self.optimistic and trial.rate_hz is None:
            raise _NeedsLookup  # claiming the rate writes: only once the chunk is known new
        trial.rate_hz = _check_rate(self.conn, trial_id, chunk.sample_rate_hz, trial.rate_hz)
        new = NewChunk(
            trial_id=trial_id,
            seq=seq,
            t0_s=chunk.t0_s,
            sample_rate_hz=chunk.sample_rate_hz,
            n_samples=chunk.n_samples,
            columns=stored_columns(chunk.columns),
            payload=request.encoded.payload,
            content_hash=request.encoded.content_hash,
            received_at=self.now,
            thresholds_in_force=chunk.thresholds_in_force,
        )
        self.new.append(new)
        self.devices.add(request.device_id)
        if trial.newest is None or seq > trial.newest[0]:
            trial.newest = (seq, chunk.t0_s)
        fields = (new.n_samples, new.t0_s, new.sample_rate_hz, new.content_hash)
        stored = self.stored[trial_id, seq] = StoredChunk(trial_id, seq, *fields, self.now)
        return stored, True


class _NeedsLookup(Exception):
    """An optimistic batch met a chunk it cannot decide without the stored seqs."""


def _same_or_conflict(stored: StoredChunk, digest: str) -> StoredChunk:
    if stored.content_hash != digest:
        raise ConflictError(
            f"Chunk {stored.seq} of trial {stored.trial_id} is already stored with different "
            "samples; a seq is written once (re-send the same samples, or use a new seq)."
        )
    return stored


def _check_place(trial_id: int, seq: int, t0_s: float, newest: tuple[int, float] | None) -> None:
    """A new chunk belongs near the trial's newest one (``newest``: seq, t0), in seq and time (422).

    Refused: a seq more than ``MAX_SEQ_AHEAD`` past the newest (a gap no device fills, which
    would make the trial unevaluable and unexportable for good), a t0 more than
    ``MAX_T0_GAP_S`` from the newest chunk's (a 1970 stamp beside a 2026 one: two time bases
    in one trial), and any |t0| over ``MAX_ABS_T0_S``.
    """
    if abs(t0_s) > MAX_ABS_T0_S:
        raise InvalidInputError(
            f"t0 = {t0_s:.6g} s is not a plausible time (|t0| at most {MAX_ABS_T0_S:.0e} s: "
            "seconds since the epoch, or since the trial's start)."
        )
    newest_seq = -1 if newest is None else newest[0]
    if seq > newest_seq + MAX_SEQ_AHEAD:
        where = "its first chunk" if newest is None else f"its newest chunk, seq {newest_seq}"
        raise InvalidInputError(
            f"seq {seq} is more than {MAX_SEQ_AHEAD} past {where} of trial {trial_id}: "
            "number chunks consecutively (the gap could never be filled)."
        )
    if newest is not None and abs(t0_s - newest[1]) > MAX_T0_GAP_S:
        raise InvalidInputError(
            f"t0 = {t0_s:.6g} s is more than {MAX_T0_GAP_S / 3600:g} h from the trial's newest "
            f"chunk (seq {newest_seq}, t0 = {newest[1]:.6g} s): one trial's chunks "
            "share one time base."
        )


def _check_rate(conn: Connection, trial_id: int, rate_hz: float, trial_rate: float | None) -> float:
    """The first chunk sets the trial's rate; later ones must agree with it (422).

    Returns the trial's rate. It is claimed only when no refusal can follow (the chunk is
    inserted next).
    """
    if trial_rate is None:
        claimed = conn.execute(_CLAIM_RATE, {"trial_id": trial_id, "rate": rate_hz})
        if claimed.rowcount == 1:
            return rate_hz
        # A concurrent first chunk (PostgreSQL) set it meanwhile.
        trial_rate = conn.scalar(_TRIAL_RATE, {"trial_id": trial_id})
        assert trial_rate is not None
    if not math.isclose(rate_hz, trial_rate, rel_tol=RATE_AGREEMENT):
        raise InvalidInputError(
            f"sample_rate_hz is {rate_hz:g} but trial {trial_id} records at "
            f"{trial_rate:g} Hz (set by its first chunk)."
        )
    return trial_rate


def _hash_of(chunk: NewChunk) -> str | None:
    """The content hash of a chunk's payload values; None when the payload is damaged."""
    try:
        values = np.frombuffer(zlib.decompress(chunk.payload), dtype="<f4")
    except zlib.error:
        return None
    n = chunk.n_samples
    if len(values) != n * len(chunk.columns):
        return None
    columns = {name: values[i * n : (i + 1) * n] for i, name in enumerate(chunk.columns)}
    return content_hash(chunk.t0_s, chunk.sample_rate_hz, columns)


def check_content_hash(chunk: NewChunk, *, where: str) -> NewChunk:
    """Refuse a chunk whose decoded values do not match its ``content_hash`` (422)."""
    if _hash_of(chunk) != chunk.content_hash:
        raise InvalidInputError(f"The values of {where} do not match its content_hash.")
    return chunk
