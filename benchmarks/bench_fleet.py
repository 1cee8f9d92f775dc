"""Benchmark: a fleet of devices long-polling their twins, against 1, 2 and 4 API processes.

The production topology (``scripts/topology.py``: ``exotune db upgrade``, uvicorn with
``API_WORKERS`` processes; no Celery worker) on a fresh PostgreSQL database, with Redis
(``EXOTUNE_REDIS_URL``: the twin's wake-ups reach every process). Through the API: per
device a subject, the device and a session of the two. The devices are asyncio tasks in
one client process (one connection each, as a device has), each long-polling its twin as
the device client does (``GET /device/state?wait=30`` with ``If-None-Match``, again at once
after each answer). Per topology, after every device holds its twin:

1. **idle** (``--idle-s``): nothing changes. Measured: the CPU of the API's process group
   (uvicorn's master and workers) and of the PostgreSQL processes serving the database,
   per second and per waiting device; the answers (a 304 per device and ``wait``).
2. **changes** (``--changes`` at ``--change-rate`` per second): a clinician renames one
   subject after another (``PATCH /subjects/{id}``; the signed document names the code, so
   the device's desired state changes). Measured: from the rename's answer to its device
   receiving the 200 with the new code (p50, p99, max), with the CPU over the phase.
3. **streaming** (``--streaming`` devices, ``--stream-s`` seconds): that many of the devices
   start a trial and stream it live over the chunk stream (``/device/stream``), a 0.1 s chunk
   of 50 samples (500 Hz, binary) every 0.1 s each, up to 16 unacknowledged (the device
   client's window; bench_stream_ingest.stream_device), while every device keeps
   long-polling. Measured: chunks/s, send → ack (p50, p99), the CPU per chunk.

Numbers are this machine's, client and servers on the same cores; "100 %" is one core.

``.venv/bin/python benchmarks/bench_fleet.py`` (``--quick``: 200 devices, 1 and 2
processes, short phases). Results with the machine go into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import os
import platform
import shutil
import statistics
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy.engine import make_url

from bench_ingest import chunk_body, device_signals
from bench_scaleout_ingest import postgres_meter, postgres_version
from bench_stream_ingest import CASE as STREAM_CASE
from bench_stream_ingest import PERIOD_S as CHUNK_PERIOD_S
from bench_stream_ingest import StreamResult, stream_device
from exotune.device.frames import STREAM_PATH
from live_server import postgres_database, running_topology
from machine import cpu_model, tree_cpu_s

API = "/api/v1"
ADMIN_URL = "postgresql://postgres@127.0.0.1:5432/test"
REDIS_URL = "redis://127.0.0.1:6379/14"
ADMIN = ("fleet-admin@clinic.example", "quiet orchard lantern one")
WAIT_S = 30
#: Devices per HTTP client (a client's pool looks through its connections on every request:
#: one client for a thousand devices made the client the bottleneck).
DEVICES_PER_CLIENT = 50
WINDOW = 16  # unacknowledged chunks per streaming device (the device client's window)
PROVISIONING = 8  # requests at once while the fleet is made (a caller has 10 in hand at most)


@dataclass
class Device:
    """One simulated device: its token, its subject, what it holds and what it was answered."""

    token: str
    subject_id: int
    session_id: int
    etag: str = ""
    code: str = ""
    answers: dict[int, int] = field(default_factory=dict)  # status → count
    renamed_at: dict[str, float] = field(default_factory=dict)  # new code → rename answered
    latencies_s: list[float] = field(default_factory=list)


@dataclass(frozen=True)
class Phase:
    """What one phase measured."""

    name: str
    seconds: float
    api_cpu_s: float
    postgres_cpu_s: float
    client_cpu_s: float  # the devices' process (this one)
    answers: dict[int, int]
    latencies_s: list[float]
    chunks: int = 0  # streamed and acknowledged (the streaming phase)


def _ok(response: httpx.Response) -> dict[str, Any]:
    if response.status_code >= 300:
        raise SystemExit(f"{response.request.method} {response.request.url}: {response.text}")
    found: dict[str, Any] = response.json()
    return found


async def provision(http: httpx.AsyncClient, n_devices: int) -> tuple[dict[str, str], list[Device]]:
    """The admin's token, and per device a subject, the device and a session of the two."""
    form = {"username": ADMIN[0], "password": ADMIN[1]}
    token = _ok(await http.post(f"{API}/auth/token", data=form))["access_token"]
    admin = {"Authorization": f"Bearer {token}"}
    gate = asyncio.Semaphore(PROVISIONING)

    async def one(k: int) -> Device:
        async with gate:
            body = {"code": f"FL-{k:05d}", "exo_model": "ewalk"}
            subject = _ok(await http.post(f"{API}/subjects", json=body, headers=admin))
            body = {"serial": f"FL-DEV-{k:05d}", "exo_model": "ewalk"}
            device = _ok(await http.post(f"{API}/devices", json=body, headers=admin))
            body = {"subject_id": subject["id"], "device_id": device["id"]}
            visit = _ok(await http.post(f"{API}/sessions", json=body, headers=admin))
            return Device(
                str(device["token"]), int(subject["id"]), int(visit["id"]), code=f"FL-{k:05d}"
            )

    return admin, list(await asyncio.gather(*(one(k) for k in range(n_devices))))


async def follow(http: httpx.AsyncClient, device: Device, stop: asyncio.Event) -> None:
    """Long-poll the twin as the device client does, until ``stop``."""
    auth = {"Authorization": f"Bearer {device.token}"}
    while not stop.is_set():
        headers = auth | ({"If-None-Match": device.etag} if device.etag else {})
        params = {"wait": WAIT_S} if device.etag else {}
        try:
            got = await http.get(f"{API}/device/state", params=params, headers=headers)
        except httpx.HTTPError:
            device.answers[0] = device.answers.get(0, 0) + 1
            await asyncio.sleep(1.0)
            continue
        device.answers[got.status_code] = device.answers.get(got.status_code, 0) + 1
        if got.status_code == 200:
            device.etag = got.headers["ETag"]
            code = got.json()["desired"]["threshold_set"]["subject_code"]
            renamed = device.renamed_at.pop(code, None)
            if renamed is not None:
                device.latencies_s.append(time.monotonic() - renamed)
        elif got.status_code != 304:
            await asyncio.sleep(float(got.headers.get("Retry-After", "1")))


@contextmanager
def fleet_topology(api_workers: int) -> Iterator[tuple[str, int, str]]:
    """The topology with ``api_workers`` API processes: (url, API pid, database name)."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}
    data_dir = Path(tempfile.mkdtemp(prefix="exotune-fleet-"))
    try:
        with postgres_database(ADMIN_URL) as database_url:
            env = base | {
                "EXOTUNE_DATABASE_URL": database_url,
                "EXOTUNE_REDIS_URL": REDIS_URL,
                "EXOTUNE_LOG_FORMAT": "json",
                "API_WORKERS": str(api_workers),
            }
            with running_topology(data_dir, env, admin=ADMIN, scale={"worker": 0}) as (url, pids):
                database = make_url(database_url).database
                assert database is not None
                yield url, pids["api.1"], database
    finally:
        shutil.rmtree(data_dir, ignore_errors=True)


async def run_fleet(
    url: str, api_pid: int, database: str, args: argparse.Namespace, n_devices: int
) -> list[Phase]:
    """Provision the fleet, let it settle, then the idle and the change phases."""
    postgres = postgres_meter(ADMIN_URL, database)
    n_clients = -(-n_devices // DEVICES_PER_CLIENT)
    limits = httpx.Limits(max_connections=DEVICES_PER_CLIENT, max_keepalive_connections=None)
    async with contextlib.AsyncExitStack() as stack:
        http = await stack.enter_async_context(httpx.AsyncClient(base_url=url, timeout=60))
        pools = [
            await stack.enter_async_context(
                httpx.AsyncClient(base_url=url, timeout=WAIT_S + 30, limits=limits)
            )
            for _ in range(n_clients)
        ]
        admin, devices = await provision(http, n_devices)
        stop = asyncio.Event()
        followers = [
            asyncio.create_task(follow(pools[k // DEVICES_PER_CLIENT], d, stop))
            for k, d in enumerate(devices)
        ]
        while any(not d.etag for d in devices):  # every device holds its twin
            await asyncio.sleep(0.2)
        await asyncio.sleep(2.0)

        async def measured(name: str, work: object) -> Phase:
            for d in devices:
                d.answers.clear()
                d.latencies_s.clear()
            api0, pg0, t0 = tree_cpu_s(api_pid), sum(postgres().values()), time.monotonic()
            me0 = time.process_time()
            await work  # type: ignore[misc]
            seconds = time.monotonic() - t0
            api1, pg1 = tree_cpu_s(api_pid), sum(postgres().values())
            client_cpu_s = time.process_time() - me0
            answers: dict[int, int] = {}
            for d in devices:
                for status, count in d.answers.items():
                    answers[status] = answers.get(status, 0) + count
            latencies = sorted(x for d in devices for x in d.latencies_s)
            return Phase(name, seconds, api1 - api0, pg1 - pg0, client_cpu_s, answers, latencies)

        async def renames() -> None:
            period = 1.0 / args.change_rate
            for k in range(args.changes):
                device = devices[k % len(devices)]
                code = f"{device.code}-R{k}"
                started = time.monotonic()
                _ok(
                    await http.patch(
                        f"{API}/subjects/{device.subject_id}", json={"code": code}, headers=admin
                    )
                )
                device.renamed_at[code] = time.monotonic()
                await asyncio.sleep(max(0.0, period - (time.monotonic() - started)))
            deadline = time.monotonic() + 10
            while any(d.renamed_at for d in devices) and time.monotonic() < deadline:
                await asyncio.sleep(0.1)

        async def streams(result: StreamResult) -> None:
            streaming = devices[: args.streaming]
            trials = []
            for device in streaming:
                made = await http.post(f"{API}/sessions/{device.session_id}/trials", headers=admin)
                trials.append(int(_ok(made)["id"]))
            n_chunks = round(args.stream_s / CHUNK_PERIOD_S)
            url = url_of(http) + STREAM_PATH
            await asyncio.gather(
                *(
                    stream_device(
                        url,
                        device.token,
                        trial_id,
                        chunk_bodies(trial_id, k, n_chunks),
                        range(n_chunks),
                        WINDOW,
                        CHUNK_PERIOD_S,
                        result,
                    )
                    for k, (device, trial_id) in enumerate(zip(streaming, trials, strict=True))
                )
            )

        streamed = StreamResult()
        phases = [
            await measured("idle", asyncio.sleep(args.idle_s)),
            await measured("changes", renames()),
        ]
        if args.streaming:
            phase = await measured("streaming", streams(streamed))
            phases.append(
                replace(
                    phase,
                    latencies_s=sorted(streamed.latencies_s),
                    chunks=sum(streamed.statuses.values()),
                )
            )
            if streamed.errors:
                print(f"  {len(streamed.errors)} chunks not stored as new: {streamed.errors[:3]}")
        missing = sum(len(d.renamed_at) for d in devices)
        if missing:
            print(f"  {missing} renames did not reach their device within 10 s")
        stop.set()
        for task in followers:
            task.cancel()
        await asyncio.gather(*followers, return_exceptions=True)
        return phases


def url_of(http: httpx.AsyncClient) -> str:
    """The ws:// address of the client's server."""
    return str(http.base_url).rstrip("/").replace("http://", "ws://", 1)


def chunk_bodies(trial_id: int, k: int, n_chunks: int) -> list[bytes]:
    """The binary EXO1 bodies of one device's trial, chunk by chunk (the stream benchmark's)."""
    signals = device_signals(STREAM_CASE.sample_rate_hz, seed=trial_id)
    t_start = 1.765e9 + 1000.0 * k
    return [chunk_body(STREAM_CASE, signals, seq, t_start) for seq in range(n_chunks)]


def _chunks(p: Phase) -> str:
    if not p.chunks:
        return "–"
    return f"{p.chunks / p.seconds:.0f}, {1000 * p.api_cpu_s / p.chunks:.2f}"


def _ms(values: list[float], q: float) -> str:
    if not values:
        return "–"
    index = min(len(values) - 1, round(q * (len(values) - 1)))
    return f"{values[index] * 1000:.0f}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--devices", type=int, default=1000)
    parser.add_argument("--processes", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument(
        "--idle-s", type=float, default=65.0, help="past a wait (30 s) and a kept twin's age (60 s)"
    )
    parser.add_argument("--changes", type=int, default=200)
    parser.add_argument("--change-rate", type=float, default=10.0, help="renames per second")
    parser.add_argument("--streaming", type=int, default=100, help="devices that also stream")
    parser.add_argument("--stream-s", type=float, default=20.0)
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    if args.quick:
        args.devices, args.processes, args.idle_s, args.changes = 200, [1, 2], 10.0, 50
        args.streaming, args.stream_s = 20, 5.0
    print(
        f"# bench_fleet on {cpu_model()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}, {postgres_version(ADMIN_URL)}, "
        f"{datetime.now().astimezone():%Y-%m-%d %H:%M %Z}; {args.devices} devices"
    )
    rows = []
    for workers in args.processes:
        with fleet_topology(workers) as (url, api_pid, database):
            phases = asyncio.run(run_fleet(url, api_pid, database, args, args.devices))
        rows += [(workers, phase) for phase in phases]
    print(
        "\n| API processes | phase | s | API CPU % | PostgreSQL CPU % | devices' CPU % "
        "| API CPU µs per device·s | answers | change → device, or send → ack: p50 / p99 / max ms "
        "| chunks/s, API CPU ms per chunk |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for workers, p in rows:
        per_device = p.api_cpu_s / p.seconds / args.devices * 1e6
        answers = ", ".join(f"{status}: {n}" for status, n in sorted(p.answers.items()))
        lat = p.latencies_s
        latency = f"{_ms(lat, 0.5)} / {_ms(lat, 0.99)} / {_ms(lat, 1.0)}" if lat else "–"
        print(
            f"| {workers} | {p.name} | {p.seconds:.0f} | {100 * p.api_cpu_s / p.seconds:.1f} "
            f"| {100 * p.postgres_cpu_s / p.seconds:.1f} | {100 * p.client_cpu_s / p.seconds:.1f} "
            f"| {per_device:.0f} | {answers} "
            f"| {latency} | {_chunks(p)} |"
        )
    if rows and all(p.latencies_s for _, p in rows if p.name == "changes"):  # renames only
        medians = [statistics.median(p.latencies_s) for _, p in rows if p.name == "changes"]
        print(f"\nmedian change → device over the topologies: {min(medians) * 1000:.0f}–"
              f"{max(medians) * 1000:.0f} ms")  # fmt: skip


if __name__ == "__main__":
    main()
