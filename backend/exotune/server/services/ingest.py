"""Device ingestion: authenticate the device, store its chunk and commit, per upload.

What a chunk must satisfy to be stored (its trial, owner, seq and content hash) is
services/chunk_store.py's, the one writer of chunks; this module is how a device's
upload gets there. It is the server's hot path (docs/benchmarks.md), and it departs
from the other services in three measured ways:

- It owns its transactions instead of using the request's session: it commits before it
  returns (the answer is sent after the commit, so an acknowledged chunk is durable), and
  a passing database failure becomes 503 with nothing written.
- With SQLite, which has one writer at a time, the uploads of this process queue for one
  lock and are written by group commit (``ChunkWriter``). Left to SQLite, contending
  connections poll for its lock with sleeps of up to 100 ms (p99 over a second at 10
  devices), and one fsync per chunk capped the rate.
- It runs prepared Core statements, not the unit of work, which cost several times the CPU.

Lock waits are bounded by ``ingest_lock_timeout_s`` (SQLite ``busy_timeout`` towards other
processes, PostgreSQL ``lock_timeout``): past it the device gets 503 and re-sends later.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from functools import partial
from typing import Any, cast

from sqlalchemy import Connection, Engine, Table, bindparam, event, select
from sqlalchemy.exc import IntegrityError

from ..db.engine import make_engine
from ..db.models import DeviceRow
from ..errors import AppError, AuthenticationError, InvalidInputError
from ..settings import Settings
from .chunk_store import StoredChunk, store_device_chunk
from .chunks import ChunkData, EncodedChunk, check_chunk, encode_chunk
from .overload import ServerBusyError, busy_message, database_busy_is_503, database_error
from .security import token_digest

log = logging.getLogger(__name__)
BAD_DEVICE_TOKEN = "This device token is not valid (it may have been rotated)."

_devices = cast(Table, DeviceRow.__table__)
_DEVICE_BY_TOKEN = select(_devices.c.id).where(_devices.c.token_hash == bindparam("digest"))


def encode(chunk: ChunkData, *, seq: int) -> EncodedChunk:
    """Check a chunk and its seq (422) and compress it (done outside any transaction)."""
    if seq < 0:
        raise InvalidInputError(f"seq must be 0 or more, not {seq}.")
    check_chunk(chunk)
    payload, digest = encode_chunk(
        chunk.columns, t0_s=chunk.t0_s, sample_rate_hz=chunk.sample_rate_hz
    )
    return EncodedChunk(chunk, payload, digest)


@dataclass(eq=False)
class _Pending:
    """A chunk waiting for the group commit; ``done`` is set once it is decided."""

    device_id: int
    trial_id: int
    seq: int
    encoded: EncodedChunk
    done: threading.Event = field(default_factory=threading.Event)
    result: tuple[StoredChunk, bool] | None = None
    error: AppError | None = None
    failure: BaseException | None = None  # the batch's database failure, if it failed


class ChunkWriter:
    """Authenticates devices and stores chunks; with SQLite, by group commit.

    PostgreSQL: one transaction per chunk (``lock_timeout`` bounded; a concurrent insert
    of the same seq by another transaction is decided again by its hash).

    SQLite has one writer at a time. Uploads queue here; whichever thread gets the write
    lock writes every queued chunk in one ``BEGIN IMMEDIATE`` transaction, commits (one
    fsync for all of them) and wakes the others: each gets its own answer, and only after
    the commit. Writes go through an engine of their own, whose ``busy_timeout`` is
    ``lock_timeout_s`` (another process holding the database lock); it is disposed with
    the app's engine.
    """

    def __init__(self, engine: Engine, settings: Settings) -> None:
        self.engine = engine
        self.lock_timeout_s = settings.ingest_lock_timeout_s
        self.is_sqlite = engine.dialect.name == "sqlite"
        self._write_lock = threading.Lock()
        self._queue: list[_Pending] = []
        self._queue_lock = threading.Lock()
        self._write_engine = engine
        if self.is_sqlite and engine.url.database not in (None, "", ":memory:"):
            self._write_engine = make_engine(settings)
            wait_ms = max(1, round(self.lock_timeout_s * 1000))
            event.listen(self._write_engine, "connect", partial(_busy_timeout, wait_ms=wait_ms))
            event.listen(engine, "engine_disposed", lambda _engine: self._write_engine.dispose())

    def authenticate(self, token: str) -> int:
        """The id of the device a bearer token belongs to, or 401."""
        with database_busy_is_503(), self.engine.connect() as conn:
            device_id = conn.scalar(_DEVICE_BY_TOKEN, {"digest": token_digest(token)})
        if device_id is None:
            raise AuthenticationError(BAD_DEVICE_TOKEN)
        return int(device_id)

    def store(
        self, *, device_id: int, trial_id: int, seq: int, encoded: EncodedChunk
    ) -> tuple[StoredChunk, bool]:
        """Store a chunk and commit; return it and whether it is new (False: a re-send)."""
        pending = _Pending(device_id, trial_id, seq, encoded)
        if not self.is_sqlite:
            return self._store_alone(pending)
        self._group_commit(pending)
        if pending.failure is not None:  # shared by the batch: each thread raises its own
            refusal = database_error(pending.failure)  # busy, disk full, read-only
            if refusal is None:
                raise RuntimeError("writing a batch of chunks failed") from pending.failure
            if not isinstance(refusal, ServerBusyError):  # a full disk: an operator must act
                log.error("chunk not stored: %s", pending.failure)
            raise refusal from pending.failure
        if pending.error is not None:
            raise pending.error
        assert pending.result is not None
        return pending.result

    def _store_alone(self, pending: _Pending) -> tuple[StoredChunk, bool]:
        with database_busy_is_503():
            try:
                return self._one_transaction(pending)
            except IntegrityError:  # another transaction committed this seq first
                return self._one_transaction(pending)  # … so its hash decides: 200 or 409

    def _one_transaction(self, pending: _Pending) -> tuple[StoredChunk, bool]:
        with self.engine.begin() as conn:
            wait_ms = max(1, round(self.lock_timeout_s * 1000))
            conn.exec_driver_sql(f"SET LOCAL lock_timeout = {wait_ms}")
            return _store(conn, pending)

    def _group_commit(self, pending: _Pending) -> None:
        """Have ``pending`` written: by this thread, or by the one writing when it queued."""
        with self._queue_lock:
            self._queue.append(pending)
        if not self._write_lock.acquire(timeout=self.lock_timeout_s):
            with self._queue_lock:
                if pending in self._queue:  # no writer took it: refuse it, unwritten
                    self._queue.remove(pending)
                    raise ServerBusyError(busy_message("The server is busy writing other chunks"))
            pending.done.wait()  # a writer holds it: its answer comes with that commit
            return
        try:
            if not pending.done.is_set():
                with self._queue_lock:
                    batch, self._queue = self._queue, []
                self._write_batch(batch)
        finally:
            self._write_lock.release()

    def _write_batch(self, batch: list[_Pending]) -> None:
        """Write and commit a batch in one transaction; decide every chunk of it."""
        try:
            with self._write_engine.connect() as conn:
                conn.exec_driver_sql("BEGIN IMMEDIATE")  # the write lock, before any read
                for pending in batch:
                    try:
                        pending.result = _store(conn, pending)
                    except AppError as exc:  # raised before the chunk wrote anything
                        pending.error = exc
                conn.commit()
        except Exception as exc:  # the database failed: nothing of the batch is stored
            for pending in batch:
                pending.result, pending.error, pending.failure = None, None, exc
        finally:
            for pending in batch:
                pending.done.set()


def _busy_timeout(dbapi_connection: Any, _record: Any, *, wait_ms: int) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute(f"PRAGMA busy_timeout={wait_ms}")
    cursor.close()


def _store(conn: Connection, pending: _Pending) -> tuple[StoredChunk, bool]:
    return store_device_chunk(
        conn,
        device_id=pending.device_id,
        trial_id=pending.trial_id,
        seq=pending.seq,
        encoded=pending.encoded,
    )
