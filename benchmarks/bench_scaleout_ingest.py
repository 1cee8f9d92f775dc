"""Benchmark: 50 devices at 500 Hz into PostgreSQL via 2 API processes (issue 7).

Starts the production topology (``scripts/topology.py``: ``exotune db upgrade``, then
uvicorn with ``API_WORKERS`` processes; no Celery worker, jobs are not measured) on a fresh
PostgreSQL database, creates an admin, a subject, 50 devices and one session per device
(``bench_ingest.register_devices``), then measures with bench_ingest's lean device clients in
``--client-processes`` processes:

1. **paced** (the acceptance): every device streams in real time as the device client does,
   a 0.1 s chunk of 50 samples (500 Hz) every 0.1 s on its own schedule (chunk k at its t0 +
   k·0.1 s, or at once when the previous answer came later), for ``--duration`` seconds;
   binary EXO1 bodies, then JSON. Offered: 50 × 500 = 25 000 samples/s.
2. **saturation**: the same 50 devices each sending the next chunk as soon as the last one
   was answered (bench_ingest's mode), ``--chunks`` chunks per device, with 2 API processes
   and then, in a second topology on a second fresh database, with 1.

The limits keep their defaults (16 uploads in flight per process, 50 chunks/s per device): a
refused chunk (429/503) is re-sent after ``Retry-After`` and counted. Every trial is read back
(``stored_exactly_once``). CPU is measured over each case for the API's process group
(uvicorn's master and its workers), the PostgreSQL processes serving the benchmark's database
plus the server's background processes (WAL writer, checkpointer …; from
``pg_stat_activity``), and the client processes; "100 %" is one core.

``flock /tmp/exotune-bench.lock .venv/bin/python benchmarks/bench_scaleout_ingest.py``
(``--quick``: 10 s paced, 20 chunks per device saturated). Results go into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url
from sqlalchemy.pool import NullPool

from bench_ingest import (
    ADMIN_EMAIL,
    ADMIN_PASSWORD,
    Bench,
    Case,
    CaseResult,
    CpuMeter,
    pid_meter,
    register_devices,
    run_case,
)
from live_server import postgres_database, running_topology
from machine import cpu_model, processes_cpu_s, tree_cpu_s

ADMIN_URL = "postgresql://postgres@127.0.0.1:5432/test"
N_DEVICES = 50
SAMPLE_RATE_HZ = 500.0
CHUNK_S = 0.1
# The processes of the PostgreSQL server that work for the benchmark: the backends of its
# database and the server's own background processes (no other database's clients).
_OUR_BACKENDS = text(
    "SELECT pid FROM pg_stat_activity WHERE datname = :database OR backend_type <> 'client backend'"
)


def postgres_meter(admin_url: str, database: str) -> CpuMeter:
    """CPU seconds so far of the PostgreSQL processes serving ``database`` (same host)."""
    engine = create_engine(
        admin_url.replace("postgresql://", "postgresql+psycopg://", 1), poolclass=NullPool
    )

    def read() -> dict[int, float]:
        with engine.connect() as conn:
            pids = list(conn.execute(_OUR_BACKENDS, {"database": database}).scalars())
        return processes_cpu_s(pids)

    return read


def postgres_version(admin_url: str) -> str:
    """The server's version string, e.g. ``PostgreSQL 15.8``."""
    engine = create_engine(
        admin_url.replace("postgresql://", "postgresql+psycopg://", 1), poolclass=NullPool
    )
    with engine.connect() as conn:
        version = str(conn.execute(text("SHOW server_version")).scalar_one())
    engine.dispose()
    return f"PostgreSQL {version.split()[0]}"


@contextmanager
def scaleout_bench(api_workers: int, n_devices: int, client_processes: int) -> Iterator[Bench]:
    """The topology with ``api_workers`` API processes on a fresh database, devices registered."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}
    data_dir = Path(tempfile.mkdtemp(prefix="exotune-scaleout-"))
    try:
        with postgres_database(ADMIN_URL) as database_url:
            env = base | {
                "EXOTUNE_DATABASE_URL": database_url,
                "API_WORKERS": str(api_workers),
            }
            with (
                running_topology(
                    data_dir, env, admin=(ADMIN_EMAIL, ADMIN_PASSWORD), scale={"worker": 0}
                ) as (api_url, pids),
                httpx.Client(base_url=api_url, timeout=60.0) as api,
            ):
                admin, sessions = register_devices(api, n_devices)
                database = make_url(database_url).database
                assert database is not None
                yield Bench(
                    api_url,
                    pid_meter(pids["api.1"], tree_cpu_s),
                    api,
                    admin,
                    sessions,
                    "lean",
                    client_processes,
                    other_cpu={"postgres": postgres_meter(ADMIN_URL, database)},
                )
    finally:
        shutil.rmtree(data_dir, ignore_errors=True)


def print_table(rows: list[tuple[str, int, CaseResult, float | None]]) -> None:
    """One line per case: (label, API processes, result, offered samples/s or None)."""
    print(
        f"{'case':<22}{'API':>4}{'chunks':>7}{'offered/s':>10}{'stored/s':>10}"
        f"{'p50 ms':>8}{'p95 ms':>8}{'p99 ms':>8}{'max ms':>8}{'refused':>8}{'errors':>7}"
        f"{'API CPU':>8}{'PG CPU':>8}{'client':>8}{'API ms/chunk':>13}{'late max':>9}"
    )
    for label, workers, r, offered in rows:
        p50, p95, p99, top = np.percentile(r.latencies_s * 1e3, [50, 95, 99, 100])
        late = f"{r.max_late_s * 1e3:.0f} ms" if offered is not None else "-"
        print(
            f"{label:<22}{workers:>4}{r.chunks:>7}"
            f"{'-' if offered is None else f'{offered:,.0f}':>10}{r.samples_per_s:>10,.0f}"
            f"{p50:>8.1f}{p95:>8.1f}{p99:>8.1f}{top:>8.1f}{r.refused:>8}{len(r.errors):>7}"
            f"{r.server_cpu_s / r.seconds:>8.0%}{r.other_cpu_s['postgres'] / r.seconds:>8.0%}"
            f"{r.client_cpu_s / r.seconds:>8.0%}{r.server_cpu_s / r.chunks * 1e3:>13.2f}{late:>9}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 s paced, 20 chunks saturated")
    parser.add_argument("--duration", type=float, default=None, help="paced seconds (60)")
    parser.add_argument("--chunks", type=int, default=None, help="saturated chunks/device (100)")
    parser.add_argument("--devices", type=int, default=N_DEVICES)
    parser.add_argument("--client-processes", type=int, default=2)
    parser.add_argument("--bodies", default="binary,json", help="bodies of the paced cases")
    args = parser.parse_args()
    duration_s = args.duration or (10.0 if args.quick else 60.0)
    n_paced = round(duration_s / CHUNK_S)
    n_saturated = args.chunks or (20 if args.quick else 100)
    offered = args.devices * SAMPLE_RATE_HZ
    print(
        f"machine: {platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, {postgres_version(ADMIN_URL)}; "
        f"{args.devices} devices at {SAMPLE_RATE_HZ:g} Hz × {CHUNK_S:g} s chunks, lean client "
        f"in {args.client_processes} processes; paced {duration_s:g} s ({n_paced} chunks per "
        f"device), saturated {n_saturated} chunks per device; "
        f"load average {os.getloadavg()[0]:.1f} at the start"
    )
    rows: list[tuple[str, int, CaseResult, float | None]] = []
    for workers in (2, 1):
        with scaleout_bench(workers, args.devices, args.client_processes) as bench:
            # Saturation first: both topologies then measure it on an empty database.
            saturated = Case("binary", SAMPLE_RATE_HZ, CHUNK_S)
            rows.append(
                ("saturated binary", workers, run_case(bench, saturated, n_saturated), None)
            )
            if workers == 2:
                for body in args.bodies.split(","):
                    paced = Case(body, SAMPLE_RATE_HZ, CHUNK_S)
                    result = run_case(bench, paced, n_paced, period_s=CHUNK_S)
                    rows.append((f"paced {body}", workers, result, offered))
    print_table(rows)
    one = next(r for label, w, r, _ in rows if w == 1)
    two = next(r for label, w, r, _ in rows if w == 2 and label.startswith("saturated"))
    p99_ratio = np.percentile(two.latencies_s, 99) / np.percentile(one.latencies_s, 99)
    print(
        f"saturated, 2 / 1 API processes: {two.samples_per_s / one.samples_per_s:.2f}x "
        f"samples/s, {p99_ratio:.2f}x p99"
    )
    for label, workers, r, _ in rows:
        for why, count in sorted(r.refused_by.items()):
            print(f"refused ({label}, {workers} API): {count} × {why}")
    print(f"load average {os.getloadavg()[0]:.1f} at the end")
    for label, workers, r, _ in rows:
        for error in r.errors[:5]:
            print(f"error ({label}, {workers} API): {error}")
    if any(r.errors for _, _, r, _ in rows):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
