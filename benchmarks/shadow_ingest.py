"""Benchmark: ingestion with a shadow candidate per device against without, on one server.

Starts ``exotune serve`` (one uvicorn process, embedded SQLite in a temporary data
directory), creates an admin, then through the API a subject, ``--devices`` (50) devices and
one session per device. Two phases follow on the same server, each with a new recording
trial per session; every device streams in real time at 500 Hz in 0.1 s chunks (50 samples,
the binary EXO1 body with angle, GRF, velocity and mode, as bench_ingest.py sends it), each
chunk due at its device's t0 + k · 0.1 s:

1. **no shadow**: the sessions have no personalization run;
2. **shadow**: each session has an active run whose candidate (a proposed threshold set,
   another W-SA / W-SD than Table I) the server replays every chunk through
   (services/shadow.py). The runs are written straight into the server's database, as the
   runs REST would leave them (``personalization_runs.candidate_set_id``);
3. **no shadow again**: the runs ended (new trials: no candidate), to show how much the
   machine itself drifted between the phases.

In both phases one WebSocket per trial watches it (``/trials/{id}/live``), as the live page
does. Measured per phase: the upload latency (PUT → 201; p50, p99, max), the samples stored
per second, the server's CPU time; in the shadow phase the **shadow lag**: the 201 of a chunk
→ its ``shadow`` message on the socket (p50, p99, max), for the chunks after the first 5 s
(before, the replay calibrates its GRF reference and their messages come together at 5 s:
reported apart), and how many shadow messages came (one per chunk is the contract).

``.venv/bin/python benchmarks/shadow_ingest.py`` (``--quick``: 10 s per phase). Results, with
the machine they ran on, go into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import websockets
from sqlalchemy import update

from bench_ingest import (
    API,
    Case,
    DeviceResult,
    LeanClient,
    _put,
    chunk_body,
    cpu_used_s,
    device_signals,
    ingest_server,
    pid_meter,
    register_devices,
    start_trials,
)
from exotune.core.types import ThresholdSet, Transition
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.models import (
    PersonalizationRunRow,
    PersonalizationStepRow,
    ThresholdSetRow,
    VisitSessionRow,
)
from exotune.server.settings import Settings
from machine import cpu_model

N_DEVICES = 50
CASE = Case("binary", 500.0, 0.1)
CALIBRATION_CHUNKS = 50  # 5 s of 0.1 s chunks: the replay's GRF calibration
CANDIDATE = ThresholdSet.default("ewalk").with_values(
    {Transition.W_SA: 45.0, Transition.SA_W: 43.0, Transition.W_SD: 8.0}
)


@dataclass
class Phase:
    """What one phase measured."""

    name: str
    chunks: int
    seconds: float
    latencies_s: np.ndarray
    server_cpu_s: float
    errors: list[str]
    max_late_s: float
    shadow_lag_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    calibration_lag_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    shadow_messages: int = 0

    @property
    def samples_per_s(self) -> float:
        """Samples stored per second of wall time."""
        return self.chunks * CASE.samples_per_chunk / self.seconds


def add_runs(data_dir: Path, session_ids: list[int]) -> None:
    """An active run with a proposed candidate in each session (in the server's database)."""
    engine = make_engine(Settings(data_dir=data_dir))
    try:
        with transaction(session_factory(engine)) as s:
            for session_id in session_ids:
                subject_id = s.get_one(VisitSessionRow, session_id).subject_id
                version = session_ids.index(session_id) + 1
                candidate = ThresholdSetRow(
                    subject_id=subject_id,
                    version=version,
                    status="proposed",
                    document=CANDIDATE.to_dict(),
                    source_method="bo",
                    metrics={},
                )
                run = PersonalizationRunRow(
                    session_id=session_id,
                    subject_id=subject_id,
                    method="bo",
                    pairs=["W-SA/SA-W", "W-SD/SD-W"],
                    budget_per_pair=30,
                    step_iterations=10,
                    quiet_s=20.0,
                    status="active",
                )
                s.add_all([candidate, run])
                s.flush()
                s.add(
                    PersonalizationStepRow(
                        run_id=run.id, number=1, trial_ids=[], threshold_set_id=candidate.id
                    )
                )
                run.candidate_set_id = candidate.id
    finally:
        engine.dispose()


def end_runs(data_dir: Path) -> None:
    """End every run (its candidate is no longer replayed: within the shadow cache's refresh)."""
    engine = make_engine(Settings(data_dir=data_dir))
    try:
        with transaction(session_factory(engine)) as s:
            s.execute(
                update(PersonalizationRunRow)
                .where(PersonalizationRunRow.status == "active")
                .values(status="ended", end_reason="stopped")
            )
    finally:
        engine.dispose()


async def watch(
    base_url: str, token: str, trial_id: int, shadow_at: dict[int, float], stop: asyncio.Event
) -> None:
    """Record when each ``shadow`` message of the trial arrives (perf_counter)."""
    uri = base_url.replace("http://", "ws://") + f"{API}/trials/{trial_id}/live"
    async with websockets.connect(
        uri, additional_headers={"Authorization": f"Bearer {token}"}, max_size=None
    ) as ws:
        while not stop.is_set():
            try:
                raw = await asyncio.wait_for(ws.recv(), timeout=0.5)
            except TimeoutError:
                continue
            message = json.loads(raw)
            if message["type"] == "shadow":
                shadow_at[message["seq"]] = time.perf_counter()


async def stream(
    base_url: str, devices: list[tuple[str, int]], n_chunks: int
) -> tuple[list[DeviceResult], list[dict[int, float]], float]:
    """Each device sends seqs 0..n_chunks-1 in real time; returns results, 201 times, seconds."""
    bodies = []
    for k, (_token, trial_id) in enumerate(devices):
        signals = device_signals(CASE.sample_rate_hz, seed=trial_id)
        t_start = 1.765e9 + 1000.0 * k
        bodies.append([chunk_body(CASE, signals, seq, t_start) for seq in range(n_chunks)])
    media = {"Content-Type": "application/octet-stream"}
    results = [DeviceResult() for _ in devices]
    stored_at: list[dict[int, float]] = [{} for _ in devices]
    clients = [LeanClient(base_url) for _ in devices]

    async def one_device(i: int) -> None:
        token, trial_id = devices[i]
        headers = {"Authorization": f"Bearer {token}"} | media
        loop = asyncio.get_running_loop()
        start = loop.time() + CASE.chunk_s * ((i * 0.618034) % 1.0)
        for seq in range(n_chunks):
            late_s = loop.time() - (start + seq * CASE.chunk_s)
            if late_s < 0:
                await asyncio.sleep(-late_s)
            results[i].max_late_s = max(results[i].max_late_s, late_s)
            url = f"{API}/device/trials/{trial_id}/chunks/{seq}"
            await _put(clients[i], url, bodies[i][seq], headers, results[i])
            stored_at[i][seq] = time.perf_counter()

    t0 = time.monotonic()
    try:
        await asyncio.gather(*(one_device(i) for i in range(len(devices))))
    finally:
        for client in clients:
            await client.aclose()
    return results, stored_at, time.monotonic() - t0


async def run_phase(
    name: str,
    base_url: str,
    admin_token: str,
    devices: list[tuple[str, int]],
    n_chunks: int,
    pid: int,
) -> Phase:
    """Stream one phase with a watcher per trial; the numbers of it."""
    shadow_at: list[dict[int, float]] = [{} for _ in devices]
    stop = asyncio.Event()
    watchers = [
        asyncio.create_task(watch(base_url, admin_token, trial_id, shadow_at[i], stop))
        for i, (_token, trial_id) in enumerate(devices)
    ]
    await asyncio.sleep(1.0)  # the sockets are open
    meter = pid_meter(pid)
    cpu0 = meter()
    results, stored_at, seconds = await stream(base_url, devices, n_chunks)
    cpu1 = meter()
    await asyncio.sleep(3.0)  # the last shadow messages
    stop.set()
    await asyncio.gather(*watchers)
    lags, calibration = [], []
    for stored, shadow in zip(stored_at, shadow_at, strict=True):
        for seq, at in shadow.items():
            (calibration if seq < CALIBRATION_CHUNKS else lags).append(at - stored[seq])
    return Phase(
        name,
        chunks=sum(len(r.latencies_s) for r in results),
        seconds=seconds,
        latencies_s=np.asarray([x for r in results for x in r.latencies_s]),
        server_cpu_s=cpu_used_s(cpu0, cpu1),
        errors=[e for r in results for e in r.errors],
        max_late_s=max(r.max_late_s for r in results),
        shadow_lag_s=np.asarray(lags),
        calibration_lag_s=np.asarray(calibration),
        shadow_messages=sum(len(s) for s in shadow_at),
    )


def _ms(values: np.ndarray, q: float) -> str:
    return f"{1000 * float(np.percentile(values, q)):.1f}" if len(values) else "–"


def print_table(phases: list[Phase]) -> None:
    print(
        "| phase | chunks | samples/s | upload p50 / p99 / max (ms) | server CPU (s) "
        "| shadow messages | shadow lag p50 / p99 / max (ms) | lag of the first 5 s, max (ms) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for p in phases:
        lag = (
            f"{_ms(p.shadow_lag_s, 50)} / {_ms(p.shadow_lag_s, 99)} / {_ms(p.shadow_lag_s, 100)}"
            if len(p.shadow_lag_s)
            else "–"
        )
        print(
            f"| {p.name} | {p.chunks} | {p.samples_per_s:,.0f} "
            f"| {_ms(p.latencies_s, 50)} / {_ms(p.latencies_s, 99)} / {_ms(p.latencies_s, 100)} "
            f"| {p.server_cpu_s:.1f} | {p.shadow_messages} | {lag} "
            f"| {_ms(p.calibration_lag_s, 100)} |"
        )


def token_of(api: httpx.Client) -> str:
    from bench_ingest import ADMIN_EMAIL, ADMIN_PASSWORD

    answer = api.post(
        f"{API}/auth/token", data={"username": ADMIN_EMAIL, "password": ADMIN_PASSWORD}
    )
    return str(answer.json()["access_token"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 s per phase")
    parser.add_argument("--seconds", type=float, default=60.0, help="streaming time per phase")
    parser.add_argument("--devices", type=int, default=N_DEVICES)
    args = parser.parse_args()
    seconds = 10.0 if args.quick else args.seconds
    n_chunks = round(seconds / CASE.chunk_s)
    print(
        f"machine: {platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}; {args.devices} devices × 500 Hz in 0.1 s chunks "
        f"(real time), {seconds:g} s per phase, one server process, embedded SQLite; "
        f"load average before: {os.getloadavg()[0]:.1f}"
    )
    data_dir = Path(tempfile.mkdtemp(prefix="exotune-bench-shadow-"))
    try:
        with (
            ingest_server(data_dir) as (base_url, pid),
            httpx.Client(base_url=base_url, timeout=60.0) as api,
        ):
            admin, sessions = register_devices(api, args.devices)
            token = token_of(api)
            session_ids = [session_id for _token, session_id in sessions]
            phases = []
            for name in ("no shadow", "shadow", "no shadow again"):
                if name == "shadow":
                    add_runs(data_dir, session_ids)
                if name == "no shadow again":
                    end_runs(data_dir)
                trials = start_trials(api, admin, session_ids)
                devices = [(t, trial) for (t, _s), trial in zip(sessions, trials, strict=True)]
                phases.append(asyncio.run(run_phase(name, base_url, token, devices, n_chunks, pid)))
    finally:
        shutil.rmtree(data_dir, ignore_errors=True)
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    print_table(phases)
    for p in phases:
        if p.errors:
            print(f"{p.name}: {len(p.errors)} errors, first: {p.errors[0]}")
        print(f"{p.name}: the latest a chunk went out after its due time: {p.max_late_s:.3f} s")
    shadow = phases[1]
    print(f"shadow messages: {shadow.shadow_messages} of {shadow.chunks} chunks")


if __name__ == "__main__":
    main()
