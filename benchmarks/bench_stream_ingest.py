"""Benchmark: the chunk stream against PUT and the raw database ceilings, SQLite and PostgreSQL.

For each database (the embedded SQLite, WAL, ``synchronous=FULL``; and a fresh PostgreSQL
database on loopback) one run of one ``exotune serve`` process measures, on the device
client's own chunks (0.1 s at 500 Hz: 50 samples, binary EXO1 with angle, GRF, velocity and
FSM mode):

1. **PUT**: ``--put-devices`` devices each PUT their next chunk after the last one's answer
   (bench_ingest's lean client and case), ``--chunks`` chunks each;
2. **stream**: ``--devices`` devices on one WebSocket each (asyncio, ``websockets``), each
   keeping ``--window`` frames in flight as the device client does (16), ``--chunks``
   chunks each; ack latency = frame sent → its ack received;
3. **stream, paced**: the same devices each sending one chunk every 0.1 s on its own
   schedule (real time, as a device streams live), for ``--paced-s`` seconds: the ack
   latency at a load a fleet would put on it;
4. **raw ceilings** on the same database, by one thread with the server idle: rows like the
   server's (same columns, the same compressed payloads) inserted into a table of their own,
   one commit per chunk and one commit per 10 chunks (SQLite: the same WAL and FULL sync).

Every trial is read back: each chunk stored exactly once. The per-device rate limit is lifted
(devices here send as fast as they are answered); the in-flight limit keeps its default.

``flock /tmp/exotune-bench.lock .venv/bin/python benchmarks/bench_stream_ingest.py``
(``--quick`` for a short run; ``--databases sqlite``; ``--paced-only``: phase 3 alone, on a
fresh server and database). Results go into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import platform
import shutil
import sqlite3
import subprocess
import tempfile
import time
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psycopg
from websockets.asyncio.client import connect

from bench_ingest import (
    ADMIN_EMAIL,
    ADMIN_PASSWORD,
    Bench,
    Case,
    chunk_body,
    device_signals,
    pid_meter,
    register_devices,
    run_case,
    start_trials,
    stored_exactly_once,
)
from exotune.device.frames import STREAM_PATH, encode_frame
from live_server import exotune_command, postgres_database, running_server
from machine import cpu_model, process_cpu_s

PG_ADMIN_URL = "postgresql://postgres@127.0.0.1:5432/test"
CASE = Case("binary", 500.0, 0.1)  # the device client's streaming chunk
PERIOD_S = 0.1


@dataclass
class StreamResult:
    """What one run of stream clients saw."""

    chunks: int = 0
    seconds: float = 0.0
    latencies_s: list[float] = field(default_factory=list)
    statuses: dict[int, int] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)
    server_cpu_s: float = 0.0
    client_cpu_s: float = 0.0

    @property
    def chunks_per_s(self) -> float:
        return self.chunks / self.seconds if self.seconds else 0.0

    def p(self, q: float) -> float:
        return float(np.percentile(np.array(self.latencies_s) * 1e3, q)) if self.latencies_s else 0


# --- stream clients (one child process) ----------------------------------------------------


async def stream_device(
    url: str,
    token: str,
    trial_id: int,
    bodies: list[bytes],
    seqs: range,
    window: int,
    period_s: float | None,
    out: StreamResult,
) -> None:
    headers = {"Authorization": f"Bearer {token}"}
    async with connect(url, additional_headers=headers, compression=None) as ws:
        sent: dict[int, float] = {}
        free = asyncio.Semaphore(window)
        done = asyncio.Event()
        expected = len(seqs)

        async def receive() -> None:
            got = 0
            async for message in ws:
                ack = _json(message)
                out.latencies_s.append(time.perf_counter() - sent.pop(ack["seq"]))
                out.statuses[ack["status"]] = out.statuses.get(ack["status"], 0) + 1
                if ack["status"] != 201:
                    out.errors.append(f"trial {trial_id} seq {ack['seq']}: {ack}")
                free.release()
                got += 1
                if got == expected:
                    done.set()
                    return

        reader = asyncio.create_task(receive())
        loop = asyncio.get_running_loop()
        phase = 0.0 if period_s is None else period_s * ((trial_id * 0.618034) % 1.0)
        start = loop.time() + phase
        for k, seq in enumerate(seqs):
            if period_s is not None:
                delay = start + k * period_s - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
            await free.acquire()
            sent[seq] = time.perf_counter()
            await ws.send(encode_frame(trial_id, seq, bodies[seq]))
        await done.wait()
        await reader


def _json(message: str | bytes) -> dict[str, Any]:
    import json

    value: dict[str, Any] = json.loads(message)
    return value


async def _stream_devices(
    base_url: str,
    devices: list[tuple[str, int]],
    n_chunks: int,
    window: int,
    period_s: float | None,
    barrier: Any,
) -> tuple[StreamResult, float, float, float]:
    url = base_url.replace("http://", "ws://") + STREAM_PATH
    bodies = {}
    for k, (_token, trial_id) in enumerate(devices):
        signals = device_signals(CASE.sample_rate_hz, seed=trial_id)
        t_start = 1.765e9 + 1000.0 * k
        bodies[trial_id] = [chunk_body(CASE, signals, seq, t_start) for seq in range(n_chunks + 1)]
    warm = StreamResult()
    await asyncio.gather(
        *(stream_device(url, t, i, bodies[i], range(1), 1, None, warm) for t, i in devices)
    )
    await asyncio.get_running_loop().run_in_executor(None, barrier.wait)
    out = StreamResult(errors=warm.errors)
    cpu0, t0 = time.process_time(), time.monotonic()
    await asyncio.gather(
        *(
            stream_device(url, t, i, bodies[i], range(1, n_chunks + 1), window, period_s, out)
            for t, i in devices
        )
    )
    return out, t0, time.monotonic(), time.process_time() - cpu0


def _stream_process(*args: Any) -> None:
    queue = args[-1]
    queue.put(asyncio.run(_stream_devices(*args[:-1])))


def run_stream(
    bench: Bench,
    n_devices: int,
    n_chunks: int,
    *,
    window: int,
    period_s: float | None,
    processes: int,
) -> StreamResult:
    """Stream ``n_chunks`` (after a warm-up chunk) from each device; read the trials back."""
    sessions = bench.sessions[:n_devices]
    trial_ids = start_trials(bench.api, bench.admin, [s for _, s in sessions])
    devices = [(t, trial_id) for (t, _), trial_id in zip(sessions, trial_ids, strict=True)]
    groups = [devices[p::processes] for p in range(processes)]
    context = mp.get_context("spawn")
    barrier = context.Barrier(processes + 1)
    queue = context.Queue()
    workers = [
        context.Process(
            target=_stream_process,
            args=(bench.base_url, group, n_chunks, window, period_s, barrier, queue),
        )
        for group in groups
    ]
    for worker in workers:
        worker.start()
    barrier.wait()
    before = bench.server_cpu()
    outcomes = [queue.get() for _ in workers]
    after = bench.server_cpu()
    for worker in workers:
        worker.join()
    result = StreamResult()
    for part, _t0, _t1, cpu_s in outcomes:
        result.latencies_s += part.latencies_s
        result.errors += part.errors
        result.client_cpu_s += cpu_s
        for status, count in part.statuses.items():
            result.statuses[status] = result.statuses.get(status, 0) + count
    result.chunks = sum(result.statuses.values())
    result.seconds = max(o[2] for o in outcomes) - min(o[1] for o in outcomes)
    result.server_cpu_s = sum(after.values()) - sum(before.values())
    result.errors += stored_exactly_once(
        bench.api, bench.admin, trial_ids, n_chunks + 1, CASE.samples_per_chunk
    )
    return result


# --- raw ceilings ---------------------------------------------------------------------------


def _raw_rows(n: int) -> list[tuple[Any, ...]]:
    """``n`` rows like the server's: a compressed 50-sample, 4-column chunk each."""
    signals = device_signals(CASE.sample_rate_hz, seed=1)
    rows = []
    for seq in range(n):
        body = chunk_body(CASE, signals, seq, 1.765e9)
        payload = zlib.compress(body[25:], 1)
        rows.append(
            (1, seq, 1.765e9 + seq * 0.1, 500.0, 50, "angle,grf,vel,mode", payload, "h" * 64)
        )
    return rows


RAW_SQL = (
    "INSERT INTO bench_raw_chunks (trial_id, seq, t0_s, sample_rate_hz, n_samples, columns,"
    " payload, content_hash, received_at) VALUES ({p}, {p}, {p}, {p}, {p}, {p}, {p}, {p}, {now})"
)


def raw_sqlite(path: Path, n: int) -> dict[int, float]:
    """Chunks/s inserting into SQLite at ``path`` (WAL, FULL), per 1 and per 10 chunks."""
    db = sqlite3.connect(path, isolation_level=None)
    db.execute("PRAGMA journal_mode=WAL")
    db.execute("PRAGMA synchronous=FULL")
    db.execute(
        "CREATE TABLE IF NOT EXISTS bench_raw_chunks (trial_id INTEGER, seq INTEGER, t0_s REAL,"
        " sample_rate_hz REAL, n_samples INTEGER, columns TEXT, payload BLOB,"
        " content_hash TEXT, received_at TEXT, PRIMARY KEY (trial_id, seq))"
    )
    sql = RAW_SQL.format(p="?", now="datetime('now')")
    out = {}
    for per in (1, 10):
        db.execute("DELETE FROM bench_raw_chunks")
        rows = _raw_rows(n)
        started = time.perf_counter()
        for i in range(0, n, per):
            db.execute("BEGIN IMMEDIATE")
            db.executemany(sql, rows[i : i + per])
            db.execute("COMMIT")
        out[per] = n / (time.perf_counter() - started)
    db.execute("DROP TABLE bench_raw_chunks")
    db.close()
    return out


def raw_postgres(url: str, n: int) -> dict[int, float]:
    """Chunks/s inserting into PostgreSQL at ``url``, per 1 and per 10 chunks."""
    conninfo = url.replace("postgresql+psycopg://", "postgresql://", 1)
    out = {}
    with psycopg.connect(conninfo) as db:
        db.execute(
            "CREATE TABLE IF NOT EXISTS bench_raw_chunks (trial_id int, seq int, t0_s float8,"
            " sample_rate_hz float8, n_samples int, columns text, payload bytea,"
            " content_hash text, received_at timestamptz, PRIMARY KEY (trial_id, seq))"
        )
        db.commit()
        sql = RAW_SQL.format(p="%s", now="now()")
        for per in (1, 10):
            db.execute("TRUNCATE bench_raw_chunks")
            db.commit()
            rows = _raw_rows(n)
            started = time.perf_counter()
            with db.cursor() as cur:
                for i in range(0, n, per):
                    cur.executemany(sql, rows[i : i + per])
                    db.commit()
            out[per] = n / (time.perf_counter() - started)
        db.execute("DROP TABLE bench_raw_chunks")
        db.commit()
    return out


# --- one database -----------------------------------------------------------------------------


@contextmanager
def served(database: str, data_dir: Path, port: int) -> Iterator[tuple[str, int, str | None]]:
    """The server on ``database``; yields (url, pid, PostgreSQL URL or None)."""
    env = os.environ | {"EXOTUNE_INGEST_MAX_CHUNKS_PER_S_PER_DEVICE": "100000"}
    if database == "sqlite":
        with running_server(data_dir, env, admin=(ADMIN_EMAIL, ADMIN_PASSWORD), port=port) as s:
            yield s[0], s[1], None
        return
    with postgres_database(PG_ADMIN_URL) as pg_url:
        env = env | {"EXOTUNE_DATABASE_URL": pg_url, "EXOTUNE_DATA_DIR": str(data_dir)}
        subprocess.run(
            [exotune_command(), "db", "upgrade"], env=env, check=True, capture_output=True
        )
        with running_server(data_dir, env, admin=(ADMIN_EMAIL, ADMIN_PASSWORD), port=port) as s:
            yield s[0], s[1], pg_url


@dataclass
class DatabaseResult:
    database: str
    put_chunks_per_s: float
    put_p99_ms: float
    put_server_ms_per_chunk: float
    stream: StreamResult | None  # None: the paced phase alone (--paced-only)
    paced: StreamResult
    raw: dict[int, float]
    errors: list[str]


def measure(database: str, args: argparse.Namespace) -> DatabaseResult:
    data_dir = Path(tempfile.mkdtemp(prefix=f"exotune-bench-stream-{database}-"))
    try:
        with (
            served(database, data_dir, args.port) as (base_url, pid, pg_url),
            httpx.Client(base_url=base_url, timeout=60.0) as api,
        ):
            n_sessions = max(args.devices, args.put_devices)
            admin, sessions = register_devices(api, n_sessions)
            meter = pid_meter(pid, process_cpu_s)
            bench = Bench(base_url, meter, api, admin, sessions, "lean", 1)

            def run_paced() -> StreamResult:
                n_chunks = round(args.paced_s / PERIOD_S)
                return run_stream(
                    bench,
                    args.devices,
                    n_chunks,
                    window=args.window,
                    period_s=PERIOD_S,
                    processes=args.client_processes,
                )

            if args.paced_only:
                paced = run_paced()
                return DatabaseResult(database, 0.0, 0.0, 0.0, None, paced, {}, paced.errors)
            put_bench = Bench(base_url, meter, api, admin, sessions[: args.put_devices], "lean", 2)
            put = run_case(put_bench, CASE, args.chunks)
            stream = run_stream(
                bench,
                args.devices,
                args.chunks,
                window=args.window,
                period_s=None,
                processes=args.client_processes,
            )
            paced = run_paced()
            raw_n = args.raw_chunks
            raw = (
                raw_sqlite(data_dir / "raw.sqlite", raw_n)
                if pg_url is None
                else raw_postgres(pg_url, raw_n)
            )
    finally:
        shutil.rmtree(data_dir, ignore_errors=True)
    return DatabaseResult(
        database,
        put.chunks / put.seconds,
        float(np.percentile(put.latencies_s * 1e3, 99)),
        put.server_cpu_s / put.chunks * 1e3,
        stream,
        paced,
        raw,
        put.errors + stream.errors + paced.errors,
    )


def report(r: DatabaseResult) -> None:
    s, p = r.stream, r.paced
    print(f"\n== {r.database}")
    if s is None:
        print(
            f"stream, paced alone: {p.chunks_per_s:8.0f} chunks/s  p50 {p.p(50):6.1f}  p95 "
            f"{p.p(95):6.1f}  p99 {p.p(99):6.1f} ms  server "
            f"{p.server_cpu_s / max(p.chunks, 1) * 1e3:.2f} ms CPU/chunk"
        )
        for error in r.errors[:5]:
            print(f"error: {error}")
        return
    print(
        f"PUT, saturated:     {r.put_chunks_per_s:8.0f} chunks/s  p99 {r.put_p99_ms:6.1f} ms"
        f"  server {r.put_server_ms_per_chunk:.2f} ms CPU/chunk"
    )
    for name, x in (("stream, saturated:", s), ("stream, paced:    ", p)):
        print(
            f"{name}  {x.chunks_per_s:8.0f} chunks/s  p50 {x.p(50):6.1f}  p95 {x.p(95):6.1f}"
            f"  p99 {x.p(99):6.1f} ms  server {x.server_cpu_s / max(x.chunks, 1) * 1e3:.2f} ms"
            f" CPU/chunk, {x.server_cpu_s / x.seconds:.0%} of a core; clients "
            f"{x.client_cpu_s / x.seconds:.0%}"
        )
    print(f"raw one commit per chunk:    {r.raw[1]:8.0f} chunks/s")
    print(f"raw one commit per 10 chunks: {r.raw[10]:8.0f} chunks/s")
    print(
        f"ratios: stream / PUT {s.chunks_per_s / r.put_chunks_per_s:.1f}x; stream / raw per "
        f"chunk {s.chunks_per_s / r.raw[1]:.2f}; stream / raw per 10 chunks "
        f"{s.chunks_per_s / r.raw[10]:.2f}"
    )
    for error in r.errors[:5]:
        print(f"error: {error}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--databases", default="sqlite,postgresql")
    parser.add_argument("--chunks", type=int, default=None, help="chunks per device and case")
    parser.add_argument("--devices", type=int, default=50, help="streaming devices")
    parser.add_argument("--put-devices", type=int, default=10, help="PUT devices")
    parser.add_argument("--window", type=int, default=16, help="frames in flight per device")
    parser.add_argument("--paced-s", type=float, default=None, help="seconds of paced stream")
    parser.add_argument("--client-processes", type=int, default=1)
    parser.add_argument("--raw-chunks", type=int, default=3000)
    parser.add_argument("--port", type=int, default=8711)
    parser.add_argument(
        "--paced-only", action="store_true", help="only the paced phase, on a fresh server"
    )
    args = parser.parse_args()
    args.chunks = args.chunks or (40 if args.quick else 300)
    args.paced_s = args.paced_s or (5.0 if args.quick else 20.0)
    print(
        f"machine: {platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}; one server process; PUT: {args.put_devices} "
        f"devices; stream: {args.devices} devices, window {args.window}, "
        f"{args.client_processes} client process(es); {args.chunks} chunks per device; "
        f"chunks of {CASE.samples_per_chunk} samples (500 Hz × 0.1 s), binary"
    )
    results = [measure(database, args) for database in args.databases.split(",")]
    for result in results:
        report(result)
    if any(r.errors for r in results):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
