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

import asyncio
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Any, cast

from sqlalchemy import Connection, Engine, Table, bindparam, event, select
from sqlalchemy.exc import IntegrityError

from ..db.engine import make_engine
from ..db.models import DeviceRow
from ..errors import AppError, AuthenticationError, InvalidInputError
from ..settings import Settings
from .chunk_store import (
    Decision,
    DeviceChunk,
    StoredChunk,
    StoredMeanwhile,
    store_device_chunks,
    touched_devices,
)
from .chunks import DEVICE_LEVEL, ChunkData, EncodedChunk, check_chunk, encode_chunk
from .overload import ServerBusyError, busy_message, database_busy_is_503, database_error
from .security import token_digest

log = logging.getLogger(__name__)
BAD_DEVICE_TOKEN = "This device token is not valid (it may have been rotated)."

_devices = cast(Table, DeviceRow.__table__)
_DEVICE_BY_TOKEN = select(_devices.c.id).where(_devices.c.token_hash == bindparam("digest"))


def encode(chunk: ChunkData, *, seq: int) -> EncodedChunk:
    """Check a chunk and its seq (422) and encode it (done outside any transaction)."""
    if seq < 0:
        raise InvalidInputError(f"seq must be 0 or more, not {seq}.")
    check_chunk(chunk)
    payload, digest = encode_chunk(
        chunk.columns, t0_s=chunk.t0_s, sample_rate_hz=chunk.sample_rate_hz, level=DEVICE_LEVEL
    )
    return EncodedChunk(chunk, payload, digest)


@dataclass(eq=False)
class _Pending:
    """A chunk waiting for the group commit; ``done`` is set once it is decided."""

    chunk: DeviceChunk
    queued_at: float = field(default_factory=time.monotonic)
    #: Set by the writer once decided (a waiting thread's); or ``on_done`` is called (the
    #: event loop's: an Event per chunk was a tenth of the stream's CPU).
    done: threading.Event | None = None
    on_done: Callable[[], None] | None = None
    decision: Decision | None = None
    failure: BaseException | None = None  # the batch's database failure, if it failed


#: Attempts at one batch: the optimistic one, then with the look-up of stored seqs (again
#: when another transaction stores one of its seqs first, on PostgreSQL).
BATCH_ATTEMPTS = 4
#: On PostgreSQL a batch is written optimistically up to this many chunks: past it the
#: INSERT's RETURNING costs more than the look-up it saves (benchmarks/bench_writer_batches.py:
#: 18 % less CPU per batch of 1–4 chunks, 7 % more at 10). SQLite counts the rows inserted
#: without RETURNING: optimistic at every size.
OPTIMISTIC_MAX_PG = 6
#: At most this many chunks in one transaction (the rest go into the next one at once).
MAX_BATCH = 1000
#: A device's ``last_seen_at`` is stamped by at most one batch this often (s).
TOUCH_EVERY_S = 1.0
#: The writer keeps its connection while batches come at least this often (s).
HOLD_CONNECTION_S = 1.0


class ChunkWriter:
    """Authenticates devices and stores chunks by group commit, on SQLite and PostgreSQL.

    Uploads (a PUT's chunk, a stream's frames) queue here; one writer thread of the process
    takes every queued chunk, writes them in one transaction, commits (one fsync for all of
    them) and wakes their uploads: each chunk gets its own answer (chunk_store's
    ``store_device_chunks`` decides each one), and only after the commit. A chunk that
    waited longer than ``lock_timeout_s`` before its batch began is refused (503), unwritten.
    A database failure fails the whole batch (503 or 507), nothing of it written.

    Writes go through an engine of their own (one more connection per process, not tested
    before each batch), disposed with the app's engine; the writer thread ends then. A
    device's ``last_seen_at`` is stamped by at most one batch per ``TOUCH_EVERY_S``. SQLite:
    ``BEGIN IMMEDIATE``, and a ``busy_timeout`` of ``lock_timeout_s`` (another process holding
    the database lock).
    PostgreSQL: a ``lock_timeout`` of ``lock_timeout_s``; when another process stored one
    of the batch's seqs meanwhile
    (``IntegrityError``), the batch is rolled back and decided again, so that seq is
    answered by its hash (200 or 409).
    """

    def __init__(self, engine: Engine, settings: Settings) -> None:
        self.engine = engine
        self.lock_timeout_s = settings.ingest_lock_timeout_s
        self.is_sqlite = engine.dialect.name == "sqlite"
        self._queue: list[_Pending] = []
        self._wake = threading.Condition()
        self._thread: threading.Thread | None = None
        self._closed = False
        self._touched: dict[int, float] = {}  # device → when a batch stamped it (the writer's)
        self._write_engine = engine
        wait_ms = max(1, round(self.lock_timeout_s * 1000))
        # One connection, for the one writer thread. Not tested before each batch (on
        # PostgreSQL that ping was a round trip per batch): a connection lost meanwhile fails
        # its batch with 503, the device re-sends, and the next batch connects again.
        own = settings.model_copy(
            update={"db_pool_size": 1, "db_max_overflow": 0, "db_pool_pre_ping": False}
        )
        if self.is_sqlite and engine.url.database not in (None, "", ":memory:"):
            self._write_engine = make_engine(own)
            event.listen(self._write_engine, "connect", partial(_busy_timeout, wait_ms=wait_ms))
        elif not self.is_sqlite:  # its lock_timeout set once per connection: a round trip less
            self._write_engine = make_engine(own)
            event.listen(self._write_engine, "connect", partial(_lock_timeout, wait_ms=wait_ms))
        event.listen(engine, "engine_disposed", self._close)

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
        (decision,) = self.store_many([DeviceChunk(device_id, trial_id, seq, encoded)])
        if isinstance(decision, AppError):
            raise decision
        return decision

    def store_many(self, chunks: list[DeviceChunk]) -> list[Decision]:
        """Store chunks; each one's decision once its batch is committed (or refused)."""
        pending = [_Pending(chunk, done=threading.Event()) for chunk in chunks]
        self._submit(pending)
        for p in pending:
            assert p.done is not None
            p.done.wait()
        return [_decision(p) for p in pending]

    async def store_async(self, chunks: list[DeviceChunk]) -> list[Decision]:
        """``store_many`` for the event loop: no thread waits for the commit."""
        if not chunks:
            return []
        loop = asyncio.get_running_loop()
        decided: asyncio.Future[None] = loop.create_future()
        left = [len(chunks)]

        def one_done() -> None:  # on the writer thread
            left[0] -= 1
            if left[0] == 0:
                loop.call_soon_threadsafe(_resolve, decided)

        pending = [_Pending(chunk, on_done=one_done) for chunk in chunks]
        self._submit(pending)
        await decided
        return [_decision(p) for p in pending]

    def _submit(self, pending: list[_Pending]) -> None:
        with self._wake:
            self._queue.extend(pending)
            if self._thread is None or not self._thread.is_alive():
                self._closed = False
                self._thread = threading.Thread(
                    target=self._run, name="exotune-chunk-writer", daemon=True
                )
                self._thread.start()
            self._wake.notify()

    def _close(self, _engine: Engine) -> None:
        """End the writer thread once the queue is written (the app's engine is disposed)."""
        with self._wake:
            self._closed = True
            self._wake.notify()
        if self._write_engine is not self.engine:
            self._write_engine.dispose()

    def _run(self) -> None:
        """Write batches while there are chunks; keep the connection between them.

        Taking it from the pool and handing it back per batch cost a checkout and a reset each
        time, at live pace once per chunk or two; it goes back once the queue stayed empty for
        ``HOLD_CONNECTION_S``, or when a batch failed.
        """
        conn: Connection | None = None
        try:
            while True:
                with self._wake:
                    while not self._queue and not self._closed:
                        # Without a connection, idle: no wake-up until a chunk comes.
                        timeout = None if conn is None else HOLD_CONNECTION_S
                        if not self._wake.wait(timeout) and conn is not None:
                            conn.close()
                            conn = None
                    if not self._queue:
                        return
                    batch, self._queue = self._queue[:MAX_BATCH], self._queue[MAX_BATCH:]
                conn = self._write_batch(batch, conn)
        finally:
            if conn is not None:
                conn.close()

    def _write_batch(self, batch: list[_Pending], conn: Connection | None) -> Connection | None:
        """Write and commit a batch in one transaction; decide every chunk of it.

        Returns the connection to write the next batch on (None after a failure).
        """
        started = time.monotonic()
        fresh = [p for p in batch if started - p.queued_at <= self.lock_timeout_s]
        if len(fresh) < len(batch):
            busy = _Refused(busy_message("The server is busy writing other chunks"))
            for p in batch:
                if p not in fresh:
                    p.decision = busy
        try:
            if fresh:
                if conn is None:
                    conn = self._write_engine.connect()
                decisions = self._decide_and_commit(conn, [p.chunk for p in fresh])
                for pending, decision in zip(fresh, decisions, strict=True):
                    pending.decision = decision
        except Exception as exc:  # the database failed: nothing of the batch is stored
            for pending in fresh:
                pending.decision, pending.failure = None, exc
            if conn is not None:
                with contextlib.suppress(Exception):  # a lost connection cannot even close
                    conn.close()
                conn = None
        finally:
            for pending in batch:
                if pending.done is not None:
                    pending.done.set()
                if pending.on_done is not None:
                    pending.on_done()
        return conn

    def _decide_and_commit(self, conn: Connection, chunks: list[DeviceChunk]) -> list[Decision]:
        """Decide and write a batch in one transaction and commit it.

        The first attempt is optimistic (chunk_store: no look-up of stored seqs; on
        PostgreSQL for small batches only, ``OPTIMISTIC_MAX_PG``); when one was stored after
        all (a re-send, or another process's transaction), the batch is rolled back and
        decided again with the look-up.
        """
        optimistic = self.is_sqlite or len(chunks) <= OPTIMISTIC_MAX_PG
        for attempt in range(1, BATCH_ATTEMPTS + 1):
            if self.is_sqlite:
                conn.exec_driver_sql("BEGIN IMMEDIATE")  # the write lock, before any read
            try:
                now = time.monotonic()
                decisions = store_device_chunks(
                    conn, chunks, seen=partial(self._seen, now=now), optimistic=optimistic
                )
                conn.commit()
                for device_id in touched_devices(decisions, chunks):
                    self._touched.setdefault(device_id, now)
                return decisions
            except (IntegrityError, StoredMeanwhile):  # a seq was stored (meanwhile)
                conn.rollback()
                optimistic = False
                if attempt == BATCH_ATTEMPTS:
                    raise
        raise AssertionError("unreachable")

    def _seen(self, device_id: int, *, now: float) -> bool:
        """Whether this writer stamped the device's ``last_seen_at`` less than
        ``TOUCH_EVERY_S`` ago (then a batch does not stamp it again: an UPDATE less)."""
        stamped = self._touched.get(device_id)
        if stamped is not None and now - stamped < TOUCH_EVERY_S:
            return True
        self._touched.pop(device_id, None)
        if len(self._touched) > 10_000:  # forget devices long gone
            self._touched = {d: t for d, t in self._touched.items() if now - t < TOUCH_EVERY_S}
        return False


def _resolve(future: asyncio.Future[None]) -> None:
    if not future.done():
        future.set_result(None)


class _Refused(ServerBusyError):
    """The 503 of the chunks that waited too long for their batch."""


def _decision(pending: _Pending) -> Decision:
    """A pending chunk's decision; the batch's database failure as its 503/507 refusal."""
    if pending.failure is None:
        assert pending.decision is not None
        return pending.decision
    refusal = database_error(pending.failure)  # busy, disk full, read-only
    if refusal is None:
        raise RuntimeError("writing a batch of chunks failed") from pending.failure
    if not isinstance(refusal, ServerBusyError):  # a full disk: an operator must act
        log.error("chunk not stored: %s", pending.failure)
    refusal.__cause__ = pending.failure
    return refusal


def _busy_timeout(dbapi_connection: Any, _record: Any, *, wait_ms: int) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute(f"PRAGMA busy_timeout={wait_ms}")
    cursor.close()


def _lock_timeout(dbapi_connection: Any, _record: Any, *, wait_ms: int) -> None:
    """PostgreSQL: every lock wait of the writer's connections bounded (committed: a
    rolled-back ``SET`` would be undone)."""
    cursor = dbapi_connection.cursor()
    cursor.execute(f"SET lock_timeout = {wait_ms}")
    cursor.close()
    dbapi_connection.commit()
