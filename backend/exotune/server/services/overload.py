"""Overload answers for chunk ingestion: 503 when busy, 429 when a device sends too fast.

Three ways an upload is refused without being stored, each with ``Retry-After``:

- too many chunk uploads in flight in this process (``ingest_max_inflight``): 503 at once,
  instead of an unbounded queue of requests that each hold a thread and a connection;
- one device faster than ``ingest_max_chunks_per_s_per_device`` (a token bucket holding
  one second's worth, at least one chunk): 429, ``Retry-After`` from the bucket;
- the database momentarily busy (SQLite locked past the wait, a PostgreSQL lock or
  statement timeout, a serialization failure or deadlock, a lost connection, PostgreSQL
  down or restarting, no free pooled connection): 503, the transaction rolled back.

A full disk (SQLite or PostgreSQL) needs an operator, and is refused the same way, with
nothing stored: 507 with ``Retry-After`` (``StorageFullError``), so a device keeps the
chunk and sends it again once there is space.

The counters live in the API process: with several processes behind a proxy, each one
applies the limits to the uploads it receives.
"""

from __future__ import annotations

import math
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError

from ..errors import AppError, RateLimitedError

BUSY_RETRY_AFTER_S = 1
# PostgreSQL SQLSTATEs that mean "try again": lock_not_available, query_canceled (a
# lock or statement timeout), serialization_failure, deadlock_detected,
# too_many_connections, cannot_connect_now, admin_shutdown, crash_shutdown; and any
# connection_exception (class 08).
RETRYABLE_SQLSTATES = frozenset(
    {"55P03", "57014", "40001", "40P01", "53300", "57P03", "57P01", "57P02"}
)
_SQLITE_BUSY_WORDS = ("database is locked", "database table is locked")  # BUSY, LOCKED
FULL_RETRY_AFTER_S = 60
POSTGRES_FULL_SQLSTATES = frozenset({"53100"})  # disk_full


class ServerBusyError(AppError):
    """The chunk was not stored because the server is busy; re-send after ``Retry-After``."""

    status_code = 503

    def __init__(self, message: str, *, retry_after_s: int = BUSY_RETRY_AFTER_S) -> None:
        super().__init__(message, headers={"Retry-After": str(retry_after_s)})
        self.retry_after_s = retry_after_s


class StorageFullError(AppError):
    """Nothing was stored because the server's disk is full (507); send it again later."""

    status_code = 507

    def __init__(self) -> None:
        super().__init__(
            "The server's disk is full; nothing was stored. Keep the data and send it again "
            f"later (retry after {FULL_RETRY_AFTER_S} s); an operator must free space.",
            headers={"Retry-After": str(FULL_RETRY_AFTER_S)},
        )


def busy_message(what: str) -> str:
    """The sentence of a 503: why, when to retry, and that nothing was stored."""
    return f"{what}; retry after {BUSY_RETRY_AFTER_S} s (nothing was stored)."


class InflightLimit:
    """At most ``limit`` uploads at once; the next one is refused (503), never queued."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._count = 0
        self._lock = threading.Lock()

    @contextmanager
    def slot(self) -> Iterator[None]:
        """Hold one of the slots while the block runs, or raise ``ServerBusyError``."""
        if not self.try_take():
            raise ServerBusyError(
                busy_message(
                    f"The server is busy: {self.limit} chunk uploads are in progress "
                    "(EXOTUNE_INGEST_MAX_INFLIGHT)"
                )
            )
        try:
            yield
        finally:
            self.give_back()

    def try_take(self) -> bool:
        """Take a slot if one is free (True); ``give_back`` returns it."""
        with self._lock:
            if self._count >= self.limit:
                return False
            self._count += 1
            return True

    def give_back(self) -> None:
        """Return a slot taken by ``try_take``."""
        with self._lock:
            self._count -= 1


class DeviceRateLimit:
    """A token bucket per device: ``rate_per_s`` chunks a second, bursts of one second's worth."""

    def __init__(self, rate_per_s: float) -> None:
        self.rate_per_s = rate_per_s
        self.capacity = max(1.0, rate_per_s)
        self._buckets: dict[int, tuple[float, float]] = {}  # device id → (tokens, at)
        self._lock = threading.Lock()

    def take(self, device_id: int, *, now: float | None = None) -> None:
        """Spend one chunk of the device's allowance, or raise ``RateLimitedError`` (429)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            tokens, at = self._buckets.get(device_id, (self.capacity, now))
            tokens = min(self.capacity, tokens + (now - at) * self.rate_per_s)
            if tokens < 1.0:
                self._buckets[device_id] = (tokens, now)
                wait_s = max(1, math.ceil((1.0 - tokens) / self.rate_per_s))
                raise RateLimitedError(
                    f"This device sends chunks faster than {self.rate_per_s:g} per second "
                    f"(EXOTUNE_INGEST_MAX_CHUNKS_PER_S_PER_DEVICE); retry after {wait_s} s "
                    "(nothing was stored).",
                    retry_after_s=wait_s,
                )
            self._buckets[device_id] = (tokens - 1.0, now)


def is_retryable(exc: BaseException) -> bool:
    """True for database errors that pass by themselves (locks, timeouts, lost connections)."""
    if isinstance(exc, PoolTimeoutError):
        return True
    if not isinstance(exc, DBAPIError):
        return False
    if exc.connection_invalidated:
        return True
    if not isinstance(exc, OperationalError):
        return False
    orig = exc.orig
    if isinstance(orig, sqlite3.OperationalError):
        return any(words in str(orig) for words in _SQLITE_BUSY_WORDS)
    sqlstate = getattr(orig, "sqlstate", None)
    if sqlstate is None or sqlstate.startswith("08"):
        # No SQLSTATE: psycopg could not connect, or lost the connection (PostgreSQL
        # restarting, refusing connections, a failover); the pool reconnects on its own.
        return True
    return sqlstate in RETRYABLE_SQLSTATES


def busy_error(exc: BaseException) -> ServerBusyError | None:
    """The 503 for a passing database failure, or None for any other error."""
    if not is_retryable(exc):
        return None
    return ServerBusyError(
        busy_message("The database is busy (locked by another write, timed out or disconnected)")
    )


def is_storage_full(exc: BaseException) -> bool:
    """True when the database refused a write because its disk is full."""
    if not isinstance(exc, OperationalError):
        return False
    orig = exc.orig
    if isinstance(orig, sqlite3.Error):  # the primary code of an extended one
        return getattr(orig, "sqlite_errorcode", -1) & 0xFF == sqlite3.SQLITE_FULL
    return getattr(orig, "sqlstate", None) in POSTGRES_FULL_SQLSTATES


def database_error(exc: BaseException) -> AppError | None:
    """The answer to a database failure a client may retry: busy (503) or disk full (507),
    with ``Retry-After`` and nothing stored; None for any other."""
    busy = busy_error(exc)
    if busy is not None:
        return busy
    return StorageFullError() if is_storage_full(exc) else None


@contextmanager
def database_busy_is_503() -> Iterator[None]:
    """Turn a database failure a client may retry into its ``AppError`` (``database_error``);
    let every other error through."""
    try:
        yield
    except (DBAPIError, PoolTimeoutError) as exc:
        refusal = database_error(exc)
        if refusal is None:
            raise
        raise refusal from exc
