"""The upload spool: chunks on disk until the server acknowledged them (SQLite, WAL, FULL).

A chunk is written here, with its seq, *before* any attempt to send it, and deleted only
on ``201`` or ``200``; a chunk the server refuses for good (``409``, ``422``, …) moves to
the ``dead_letters`` table with the server's answer. Nothing leaves otherwise, so a crash,
a reboot or a dead network loses nothing, and the next process re-sends oldest first.

The seq of each trial is allocated here, in the same transaction as the chunk, and the
counter outlives the chunks (``trial_seqs``), so a restarted client continues a trial's
numbering instead of re-using a seq (which the server would answer with 409).
"""

from __future__ import annotations

import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS chunks (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    trial_id INTEGER NOT NULL,
    seq INTEGER NOT NULL,
    content_type TEXT NOT NULL,
    body BLOB NOT NULL,
    n_samples INTEGER NOT NULL,
    created_at REAL NOT NULL,
    attempts INTEGER NOT NULL DEFAULT 0,
    last_error TEXT,
    in_force TEXT,
    UNIQUE (trial_id, seq)
);
CREATE TABLE IF NOT EXISTS trial_seqs (
    trial_id INTEGER PRIMARY KEY,
    next_seq INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS dead_letters (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    trial_id INTEGER NOT NULL,
    seq INTEGER NOT NULL,
    content_type TEXT NOT NULL,
    body BLOB NOT NULL,
    n_samples INTEGER NOT NULL,
    created_at REAL NOT NULL,
    attempts INTEGER NOT NULL,
    status INTEGER NOT NULL,
    detail TEXT NOT NULL,
    dead_at REAL NOT NULL
);
"""


@dataclass(frozen=True, slots=True)
class SpooledChunk:
    """One chunk waiting in the spool."""

    id: int
    trial_id: int
    seq: int
    content_type: str
    body: bytes
    n_samples: int
    created_at: float
    attempts: int
    in_force: str | None = None  # JSON: which set judged the chunk's samples (thresholds_in_force)


@dataclass(frozen=True, slots=True)
class DeadLetter:
    """A chunk the server refused for good, with its answer."""

    id: int
    trial_id: int
    seq: int
    n_samples: int
    status: int
    detail: str
    body: bytes


class Spool:
    """The spool of one device; safe to share between threads (one connection, one lock)."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)
        self._db = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA busy_timeout=5000")
        self._db.executescript(SCHEMA)
        columns = {row[1] for row in self._db.execute("PRAGMA table_info(chunks)")}
        if "in_force" not in columns:  # a spool of a client before exploration trials
            self._db.execute("ALTER TABLE chunks ADD COLUMN in_force TEXT")

    def pragmas(self) -> dict[str, object]:
        """The durability settings in force (``journal_mode``, ``synchronous``: 2 = FULL)."""
        with self._lock:
            return {
                name: self._db.execute(f"PRAGMA {name}").fetchone()[0]
                for name in ("journal_mode", "synchronous")
            }

    def close(self) -> None:
        """Close the database (pending chunks stay on disk)."""
        with self._lock:
            self._db.close()

    def __enter__(self) -> Spool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def append(
        self,
        trial_id: int,
        body: bytes,
        *,
        content_type: str,
        n_samples: int,
        in_force: str | None = None,
    ) -> int:
        """Store a chunk under the trial's next seq (durably, before any send); return the seq."""
        with self._lock:
            db = self._db
            db.execute("BEGIN IMMEDIATE")
            try:
                row = db.execute(
                    "SELECT next_seq FROM trial_seqs WHERE trial_id = ?", (trial_id,)
                ).fetchone()
                seq = 0 if row is None else int(row[0])
                db.execute(
                    "INSERT INTO chunks (trial_id, seq, content_type, body, n_samples, created_at,"
                    " in_force) VALUES (?, ?, ?, ?, ?, ?, ?)",
                    (trial_id, seq, content_type, body, n_samples, time.time(), in_force),
                )
                db.execute(
                    "INSERT INTO trial_seqs (trial_id, next_seq) VALUES (?, ?) "
                    "ON CONFLICT (trial_id) DO UPDATE SET next_seq = excluded.next_seq",
                    (trial_id, seq + 1),
                )
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
            self._changed.notify_all()
            return seq

    def oldest(self) -> SpooledChunk | None:
        """The oldest chunk waiting, or None."""
        found = self.oldest_chunks(1)
        return found[0] if found else None

    def oldest_chunks(self, limit: int) -> list[SpooledChunk]:
        """The ``limit`` oldest chunks waiting, oldest first (a window of them in flight)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT id, trial_id, seq, content_type, body, n_samples, created_at, attempts,"
                " in_force FROM chunks ORDER BY id LIMIT ?",
                (limit,),
            ).fetchall()
        return [SpooledChunk(*row) for row in rows]

    def after(self, chunk_id: int, limit: int) -> list[SpooledChunk]:
        """Up to ``limit`` chunks waiting, oldest first, spooled after chunk ``chunk_id``."""
        with self._lock:
            rows = self._db.execute(
                "SELECT id, trial_id, seq, content_type, body, n_samples, created_at, attempts,"
                " in_force FROM chunks WHERE id > ? ORDER BY id LIMIT ?",
                (chunk_id, limit),
            ).fetchall()
        return [SpooledChunk(*row) for row in rows]

    def wait_for_chunk(self, timeout_s: float) -> SpooledChunk | None:
        """The oldest chunk, waiting up to ``timeout_s`` for one to be appended."""
        found = self.oldest()
        if found is not None:
            return found
        with self._changed:
            self._changed.wait(timeout_s)
        return self.oldest()

    def acknowledge(self, chunk_id: int) -> None:
        """Delete a chunk the server acknowledged (201 or 200)."""
        with self._lock:
            self._db.execute("DELETE FROM chunks WHERE id = ?", (chunk_id,))
            self._changed.notify_all()

    def record_failure(self, chunk_id: int, error: str) -> None:
        """Count a failed attempt (the chunk stays, to be re-sent)."""
        with self._lock:
            self._db.execute(
                "UPDATE chunks SET attempts = attempts + 1, last_error = ? WHERE id = ?",
                (error[:2000], chunk_id),
            )

    def dead_letter(self, chunk: SpooledChunk, *, status: int, detail: str) -> None:
        """Move a chunk the server refused for good to ``dead_letters`` (one transaction)."""
        with self._lock:
            db = self._db
            db.execute("BEGIN IMMEDIATE")
            try:
                db.execute(
                    "INSERT INTO dead_letters (trial_id, seq, content_type, body, n_samples,"
                    " created_at, attempts, status, detail, dead_at)"
                    " SELECT trial_id, seq, content_type, body, n_samples, created_at,"
                    " attempts + 1, ?, ?, ? FROM chunks WHERE id = ?",
                    (status, detail, time.time(), chunk.id),
                )
                db.execute("DELETE FROM chunks WHERE id = ?", (chunk.id,))
                db.execute("COMMIT")
            except BaseException:
                db.execute("ROLLBACK")
                raise
            self._changed.notify_all()

    def pending_count(self) -> int:
        """Chunks waiting to be sent."""
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM chunks").fetchone()[0])

    def pending_seqs(self, trial_id: int) -> list[int]:
        """Seqs of one trial still waiting, in order."""
        with self._lock:
            rows = self._db.execute(
                "SELECT seq FROM chunks WHERE trial_id = ? ORDER BY seq", (trial_id,)
            ).fetchall()
        return [int(r[0]) for r in rows]

    def dead_letter_count(self) -> int:
        """Chunks the server refused for good."""
        with self._lock:
            return int(self._db.execute("SELECT COUNT(*) FROM dead_letters").fetchone()[0])

    def dead_letters(self) -> list[DeadLetter]:
        """Every dead-lettered chunk, oldest first."""
        with self._lock:
            rows = self._db.execute(
                "SELECT id, trial_id, seq, n_samples, status, detail, body "
                "FROM dead_letters ORDER BY id"
            ).fetchall()
        return [DeadLetter(*r) for r in rows]

    def wait_until_empty(self, timeout_s: float) -> bool:
        """Block until no chunk is waiting (True) or ``timeout_s`` passed (False)."""
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while True:
                count = int(self._db.execute("SELECT COUNT(*) FROM chunks").fetchone()[0])
                if count == 0:
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.2))
