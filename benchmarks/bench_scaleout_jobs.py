"""Benchmark: N parallel BO tuning jobs on 1 and on 2 Celery workers (issue 7).

For each worker count W (``--workers 1,2``) in one run: a fresh PostgreSQL database, the
production topology of deploy/Procfile (``scripts/topology.py``: ``exotune db upgrade``, one
API process, W ``exotune worker`` processes of concurrency 1, a Celery queue of its own on the
machine's Redis). Through the HTTP API, as a clinic would: an admin registers a device and a
clinician; the clinician makes N subjects (S-BENCH-01 …), a session each, and imports a few
simulated trials of each as trial files. Then N BO jobs are submitted one right after the
other and polled until every one has finished.

Per W: makespan (the first job's ``created_at`` → the last ``finished_at``), throughput,
queue latency (``created_at`` → ``started_at``) p50 / max, run time (``started_at`` →
``finished_at``) p50, whether every job succeeded with exactly one proposed threshold set,
and the CPU seconds the worker and API process groups spent meanwhile; then the ratio of the
throughputs. ``--local`` adds the same jobs on ``exotune serve`` with the local job pool
(``EXOTUNE_JOB_WORKERS=2``) as a comparison row.

``.venv/bin/python benchmarks/bench_scaleout_jobs.py`` (``--quick``: 4 jobs of 8
iterations). Results, with the machine they ran on, go into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from uuid import uuid4

import httpx

from exotune.core.sim import simulate_cohort
from exotune.core.trialio import format_trial
from live_server import exotune_command, postgres_database, running_server, running_topology
from machine import cpu_model, process_cpu_s, tree_cpu_s

API = "/api/v1"
PASSWORD = "quiet orchard lantern"
ADMIN = ("bench-admin@clinic.example", PASSWORD)
CLINICIAN = "bench-clin@clinic.example"
PG_ADMIN = "postgresql://postgres@127.0.0.1:5432/test"
REDIS = "redis://127.0.0.1:6379/6"
FINISHED = ("succeeded", "failed", "cancelled")
POLL_S = 0.25
JOBS_TIMEOUT_S = 1800.0

# CPU seconds so far of each measured part of a running deployment ("workers", "api").
CpuProbe = Callable[[], dict[str, float]]


@dataclass
class Run:
    """The jobs of one deployment as the API showed them at the end, and what they cost."""

    label: str
    jobs: list[dict[str, Any]]
    one_proposed_set_each: bool
    cpu_s: dict[str, float]
    load: tuple[float, float]  # 1-min load average before and after the jobs


def trial_files(n_subjects: int, n_trials: int) -> dict[str, list[str]]:
    """Simulated eWALK trials (typical and outlier subjects) as trial files, by subject code."""
    cohort = simulate_cohort(
        n_subjects, seed=7, exo_model="ewalk", profile="mixed", n_trials=n_trials
    )
    files = {}
    for k, (_params, trials) in enumerate(cohort, start=1):
        code = f"S-BENCH-{k:02d}"
        files[code] = [
            format_trial(replace(t.trial, metadata=dict(t.trial.metadata) | {"subject": code}))
            for t in trials
        ]
    return files


def _ok(response: httpx.Response) -> Any:
    if response.status_code >= 300:
        raise SystemExit(f"{response.request.method} {response.request.url}: {response.text}")
    return response.json()


def _login(api: httpx.Client, email: str) -> dict[str, str]:
    token = _ok(api.post(f"{API}/auth/token", data={"username": email, "password": PASSWORD}))
    return {"Authorization": f"Bearer {token['access_token']}"}


def provision(api: httpx.Client, files: dict[str, list[str]]) -> tuple[dict[str, str], list[int]]:
    """A clinician, and per subject code a device, a subject, a session and its imported
    trials; returns the clinician's headers and the subject ids."""
    admin = _login(api, ADMIN[0])
    user = {"email": CLINICIAN, "role": "clinician", "password": PASSWORD}
    _ok(api.post(f"{API}/users", json=user, headers=admin))
    clinician = _login(api, CLINICIAN)
    subject_ids = []
    for k, (code, texts) in enumerate(files.items(), start=1):
        device = {"serial": f"EW-BENCH-{k:02d}", "exo_model": "ewalk"}  # one exo per subject
        device_id = _ok(api.post(f"{API}/devices", json=device, headers=admin))["id"]
        subject = {"code": code, "exo_model": "ewalk"}
        subject_id = _ok(api.post(f"{API}/subjects", json=subject, headers=clinician))["id"]
        visit = {"subject_id": subject_id, "device_id": device_id}
        session_id = _ok(api.post(f"{API}/sessions", json=visit, headers=clinician))["id"]
        for n, text in enumerate(texts, start=1):
            upload = {"file": (f"{code}-trial{n}.csv", text.encode())}
            url = f"{API}/sessions/{session_id}/trials/import"
            _ok(api.post(url, files=upload, headers=clinician))
        subject_ids.append(subject_id)
    return clinician, subject_ids


def run_jobs(
    api: httpx.Client,
    clinician: dict[str, str],
    subject_ids: list[int],
    *,
    label: str,
    pair: str,
    iterations: int,
    cpu: CpuProbe,
) -> Run:
    """Submit one BO job per subject, one right after the other; poll until all finished."""
    load_before, cpu_before = os.getloadavg()[0], cpu()
    submitted = []
    for k, subject_id in enumerate(subject_ids, start=1):
        body = {"method": "bo", "pair": pair, "iterations": iterations, "seed": k}
        url = f"{API}/subjects/{subject_id}/tuning-jobs"
        submitted.append(_ok(api.post(url, json=body, headers=clinician)))
    done: dict[int, dict[str, Any]] = {}
    deadline = time.monotonic() + JOBS_TIMEOUT_S
    while len(done) < len(submitted):
        if time.monotonic() > deadline:
            raise SystemExit(f"{label}: jobs not finished after {JOBS_TIMEOUT_S:g} s")
        time.sleep(POLL_S)
        for job in submitted:
            if job["id"] not in done:
                now = _ok(api.get(f"{API}/tuning-jobs/{job['id']}", headers=clinician))
                if now["status"] in FINISHED:
                    done[job["id"]] = now
    cpu_after, load_after = cpu(), os.getloadavg()[0]
    jobs = [done[job["id"]] for job in submitted]
    one_each = True
    for job in jobs:
        sets = _ok(api.get(f"{API}/subjects/{job['subject_id']}/threshold-sets", headers=clinician))
        mine = [s for s in sets if s["tuning_job_id"] == job["id"]]
        one_each &= len(mine) == 1 and mine[0]["status"] == "proposed"
    used = {name: cpu_after[name] - cpu_before[name] for name in cpu_after}
    return Run(label, jobs, one_each, used, (load_before, load_after))


def _t(iso: str) -> float:
    moment = datetime.fromisoformat(iso)
    if moment.tzinfo is None:  # the server's times are UTC
        moment = moment.replace(tzinfo=UTC)
    return moment.timestamp()


def base_env() -> dict[str, str]:
    """This process's environment without any EXOTUNE_* variable."""
    return {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}


def on_celery(workers: int, args: argparse.Namespace, files: dict[str, list[str]]) -> Run:
    """The jobs on the topology with ``workers`` Celery workers of concurrency 1."""
    with (
        postgres_database(PG_ADMIN) as url,
        tempfile.TemporaryDirectory(prefix="exotune-scaleout-") as tmp,
    ):
        env = base_env() | {
            "EXOTUNE_DATABASE_URL": url,
            "EXOTUNE_JOB_BACKEND": "celery",
            "EXOTUNE_REDIS_URL": REDIS,
            "EXOTUNE_CELERY_QUEUE": f"exotune-bench-{uuid4().hex[:8]}",
            "WORKER_CONCURRENCY": "1",
            "API_WORKERS": "1",
        }
        topology = running_topology(Path(tmp) / "data", env, admin=ADMIN, scale={"worker": workers})
        with topology as (api_url, pids), httpx.Client(base_url=api_url, timeout=60) as api:
            worker_pids = [pid for name, pid in pids.items() if name.startswith("worker")]

            def cpu() -> dict[str, float]:
                return {
                    "workers": sum(tree_cpu_s(pid) for pid in worker_pids),
                    "api": tree_cpu_s(pids["api.1"]),
                }

            clinician, subject_ids = provision(api, files)
            return run_jobs(
                api,
                clinician,
                subject_ids,
                label=f"Celery, {workers} worker{'s' if workers > 1 else ''} × concurrency 1",
                pair=args.pair,
                iterations=args.iterations,
                cpu=cpu,
            )


def on_local(job_workers: int, args: argparse.Namespace, files: dict[str, list[str]]) -> Run:
    """The jobs on one ``exotune serve`` with its local pool of ``job_workers`` processes."""
    with (
        postgres_database(PG_ADMIN) as url,
        tempfile.TemporaryDirectory(prefix="exotune-scaleout-") as tmp,
    ):
        data_dir = Path(tmp) / "data"
        data_dir.mkdir()
        env = base_env() | {
            "EXOTUNE_DATABASE_URL": url,
            "EXOTUNE_JOB_BACKEND": "local",
            "EXOTUNE_JOB_WORKERS": str(job_workers),
            "EXOTUNE_DATA_DIR": str(data_dir),
        }
        subprocess.run(  # production's release step: the schema before the server
            [exotune_command(), "db", "upgrade"], env=env, check=True, capture_output=True
        )
        server = running_server(data_dir, env, admin=ADMIN)
        with server as (api_url, pid), httpx.Client(base_url=api_url, timeout=60) as api:

            def cpu() -> dict[str, float]:
                own = process_cpu_s(pid)  # the API; its children are the job processes
                return {"workers": tree_cpu_s(pid) - own, "api": own}

            clinician, subject_ids = provision(api, files)
            return run_jobs(
                api,
                clinician,
                subject_ids,
                label=f"local pool, {job_workers} job processes (`exotune serve`)",
                pair=args.pair,
                iterations=args.iterations,
                cpu=cpu,
            )


def summary(run: Run) -> dict[str, Any]:
    """The numbers of a run's table row."""
    created = [_t(job["created_at"]) for job in run.jobs]
    started = [_t(job["started_at"]) for job in run.jobs]
    finished = [_t(job["finished_at"]) for job in run.jobs]
    makespan_s = max(finished) - min(created)
    waits = [s - c for c, s in zip(created, started, strict=True)]
    runs = [f - s for s, f in zip(started, finished, strict=True)]
    return {
        "makespan_s": makespan_s,
        "jobs_per_min": 60 * len(run.jobs) / makespan_s,
        "wait_p50_s": statistics.median(waits),
        "wait_max_s": max(waits),
        "run_p50_s": statistics.median(runs),
        "parallelism": sum(runs) / makespan_s,
        "ok": all(job["status"] == "succeeded" for job in run.jobs) and run.one_proposed_set_each,
    }


def print_table(runs: list[Run]) -> None:
    print(
        "| deployment | jobs | makespan (s) | jobs/min | queue latency p50 / max (s) "
        "| run time p50 (s) | jobs running at once (mean) | all succeeded, 1 proposed set each "
        "| CPU s: workers / API | worker CPU per job (s) | load 1 min before → after |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|")
    for run in runs:
        row = summary(run)
        print(
            f"| {run.label} | {len(run.jobs)} | {row['makespan_s']:.1f} "
            f"| {row['jobs_per_min']:.2f} | {row['wait_p50_s']:.1f} / {row['wait_max_s']:.1f} "
            f"| {row['run_p50_s']:.1f} | {row['parallelism']:.2f} "
            f"| {'yes' if row['ok'] else 'NO'} "
            f"| {run.cpu_s['workers']:.1f} / {run.cpu_s['api']:.1f} "
            f"| {run.cpu_s['workers'] / len(run.jobs):.2f} "
            f"| {run.load[0]:.1f} → {run.load[1]:.1f} |"
        )


@contextmanager
def timed(what: str) -> Iterator[None]:
    start = time.monotonic()
    yield
    print(f"{what}: {time.monotonic() - start:.0f} s", file=sys.stderr)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4 jobs of 8 iterations")
    parser.add_argument("--subjects", type=int, default=8, help="subjects = jobs (N)")
    parser.add_argument("--iterations", type=int, default=20, help="BO evaluations per job")
    parser.add_argument("--trials", type=int, default=3, help="imported trials per subject")
    parser.add_argument("--pair", default="W-SD")
    parser.add_argument(
        "--workers", default="1,2", help="Celery worker counts, in order (1,2,1,2 repeats)"
    )
    parser.add_argument("--local", action="store_true", help="add the local-pool comparison")
    args = parser.parse_args()
    if args.quick:
        args.subjects, args.iterations = 4, 8
    counts = [int(w) for w in args.workers.split(",")]
    print(
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, machine: {platform.machine()}, "
        f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
        f"{args.subjects} BO jobs ({args.pair}, {args.iterations} iterations, "
        f"{args.trials} trials per subject), load {os.getloadavg()[0]:.1f}"
    )
    files = trial_files(args.subjects, args.trials)
    runs = []
    for workers in counts:
        with timed(f"{workers} Celery worker(s)"):
            runs.append(on_celery(workers, args, files))
    if args.local:
        with timed("local pool"):
            runs.append(on_local(2, args, files))
    print_table(runs)
    rates: dict[int, list[float]] = {}
    for workers, run in zip(counts, runs, strict=False):
        rates.setdefault(workers, []).append(summary(run)["jobs_per_min"])
    if 1 in rates:
        for workers, values in rates.items():
            if workers != 1:
                ratio = statistics.mean(values) / statistics.mean(rates[1])
                print(f"throughput ratio, {workers} workers / 1 worker: {ratio:.2f}")
    for run in runs:
        failed = [job for job in run.jobs if job["status"] != "succeeded"]
        for job in failed:
            print(f"{run.label}: job {job['id']} {job['status']}: {job['error']}")


if __name__ == "__main__":
    main()
