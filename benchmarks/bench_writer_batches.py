"""Benchmark: the chunk writer's cost per batch at live pace, optimistic or with the look-up.

At live pace a group commit holds one or two chunks (devices send a chunk every 0.1 s each),
so the writer's per-batch work, not the per-chunk work, sets how many streaming devices a
process carries (docs/deployment.md). This measures that work in process, without HTTP:
the writer's own transaction (services/chunk_store.py's ``store_device_chunks`` and the
commit; SQLite ``BEGIN IMMEDIATE``, WAL, ``synchronous=FULL``), on the server's own schema
(migrated) with real trials, for batches of 1, 2 and 10 new chunks (the device client's
0.1 s chunks at 500 Hz, binary EXO1 with angle, GRF, velocity and FSM mode), each way:

- **look-up**: the stored seqs of the batch looked up first (the way before 2026-12-25);
- **optimistic**: no look-up; the INSERT proves the seqs new (the writer's first attempt).

Reported per batch: the writing thread's CPU time (``time.thread_time``; the best of
``--repeats`` rounds, the two ways interleaved, so a machine busy with something else
costs both alike) and its wall time. Instruction counts, which load does not change, come
from running it under callgrind twice with two ``--batches`` and taking the difference
(docs/benchmarks.md gives the commands).

``flock /tmp/exotune-bench.lock .venv/bin/python benchmarks/bench_writer_batches.py``
(``--databases sqlite``; ``--sizes 1``). Results go into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import itertools
import os
import platform
import shutil
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Engine
from sqlalchemy.orm import Session

from bench_ingest import chunk_body, device_signals
from bench_stream_ingest import CASE, PG_ADMIN_URL
from exotune.server.api.ingest import BINARY_TYPE, parse_chunk
from exotune.server.db.engine import make_engine
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import (
    DeviceRow,
    SubjectRow,
    TrialRow,
    UserRow,
    VisitSessionRow,
)
from exotune.server.schemas.trials import StreamChunkIn
from exotune.server.services import ingest
from exotune.server.services.chunk_store import DeviceChunk, store_device_chunks
from exotune.server.settings import Settings
from live_server import postgres_database
from machine import cpu_model

N_TRIALS = 10  # devices streaming into the database, one trial each


@contextmanager
def database(kind: str) -> Iterator[Engine]:
    """A migrated, empty database of ``kind`` (sqlite or postgresql), as the server has it."""
    data_dir = Path(tempfile.mkdtemp(prefix=f"exotune-bench-writer-{kind}-"))
    try:
        if kind == "sqlite":
            engine = make_engine(Settings(data_dir=data_dir))
            upgrade(engine)
            yield engine
            engine.dispose()
            return
        with postgres_database(PG_ADMIN_URL) as url:
            engine = make_engine(Settings(data_dir=data_dir, database_url=url))
            upgrade(engine)
            yield engine
            engine.dispose()
    finally:
        shutil.rmtree(data_dir, ignore_errors=True)


def recording_trials(engine: Engine) -> list[tuple[int, int]]:
    """``N_TRIALS`` recording trials, each of a session on a device of its own: (device, trial)."""
    with Session(engine) as s, s.begin():
        user = UserRow(email="bench@clinic.example", password_hash="-", role="clinician")
        subject = SubjectRow(code="S-BENCH", exo_model="ewalk")
        s.add_all([user, subject])
        s.flush()
        out = []
        for k in range(N_TRIALS):
            device = DeviceRow(serial=f"EW-B{k:03d}", exo_model="ewalk", token_hash=f"{k:064x}")
            s.add(device)
            s.flush()
            visit = VisitSessionRow(subject_id=subject.id, device_id=device.id, created_by=user.id)
            s.add(visit)
            s.flush()
            trial = TrialRow(session_id=visit.id, number=1, status="recording")
            s.add(trial)
            s.flush()
            out.append((device.id, trial.id))
        return out


class Chunks:
    """The next chunks of the trials, round robin, parsed and encoded as the server does."""

    def __init__(self, trials: list[tuple[int, int]]) -> None:
        self.trials = trials
        self.signals = device_signals(CASE.sample_rate_hz, seed=1)
        self.seqs = dict.fromkeys((t for _, t in trials), 0)
        self.turn = itertools.cycle(trials)

    def take(self, n: int) -> list[DeviceChunk]:
        out = []
        for device_id, trial_id in itertools.islice(self.turn, n):
            seq = self.seqs[trial_id]
            self.seqs[trial_id] = seq + 1
            body = chunk_body(CASE, self.signals, seq, 1.765e9 + 1000.0 * trial_id)
            data = parse_chunk(BINARY_TYPE, body, None, model=StreamChunkIn)
            out.append(DeviceChunk(device_id, trial_id, seq, ingest.encode(data, seq=seq)))
        return out


def write(
    engine: Engine, batches: list[list[DeviceChunk]], *, optimistic: bool
) -> tuple[float, float]:
    """Write the batches as the writer does; (CPU s, wall s) of this thread."""
    sqlite = engine.dialect.name == "sqlite"
    with engine.connect() as conn:
        cpu, wall = time.thread_time(), time.perf_counter()
        for batch in batches:
            if sqlite:
                conn.exec_driver_sql("BEGIN IMMEDIATE")
            store_device_chunks(conn, batch, optimistic=optimistic)
            conn.commit()
        return time.thread_time() - cpu, time.perf_counter() - wall


def measure(kind: str, sizes: list[int], n_batches: int, repeats: int) -> None:
    with database(kind) as engine:
        chunks = Chunks(recording_trials(engine))
        write(engine, [chunks.take(N_TRIALS)], optimistic=False)  # each trial's rate claimed
        for size in sizes:
            best: dict[bool, tuple[float, float]] = {}
            for _round in range(repeats):
                for optimistic in (False, True):
                    batches = [chunks.take(size) for _ in range(n_batches)]
                    cpu, wall = write(engine, batches, optimistic=optimistic)
                    old = best.get(optimistic, (float("inf"), float("inf")))
                    best[optimistic] = (min(old[0], cpu), min(old[1], wall))
            for optimistic, (cpu, wall) in best.items():
                name = "optimistic" if optimistic else "look-up   "
                print(
                    f"{kind:10s} batch {size:2d} {name}: CPU {cpu / n_batches * 1e6:5.0f} µs/batch"
                    f" ({cpu / n_batches / size * 1e6:4.0f} µs/chunk), wall"
                    f" {wall / n_batches * 1e6:5.0f} µs/batch"
                )
            saved = 1 - best[True][0] / best[False][0]
            print(f"{kind:10s} batch {size:2d}: optimistic saves {saved:.0%} of the CPU")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--databases", default="sqlite,postgresql")
    parser.add_argument("--sizes", default="1,2,10", help="chunks per batch")
    parser.add_argument("--batches", type=int, default=400, help="batches per round and way")
    parser.add_argument("--repeats", type=int, default=5, help="rounds; the best one counts")
    args = parser.parse_args()
    print(
        f"machine: {platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}; {N_TRIALS} recording trials; chunks of "
        f"{CASE.samples_per_chunk} samples (500 Hz × 0.1 s), binary; best of {args.repeats}"
    )
    sizes = [int(s) for s in args.sizes.split(",")]
    for kind in args.databases.split(","):
        measure(kind, sizes, args.batches, args.repeats)


if __name__ == "__main__":
    main()
