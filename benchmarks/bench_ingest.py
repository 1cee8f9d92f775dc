"""Benchmark: chunk ingestion through a real server (target ≥ 250 000 samples/s per API process).

Starts ``exotune serve`` (one uvicorn process, embedded SQLite in a temporary data
directory: WAL, ``synchronous=FULL``), creates an admin with ``exotune users create``, then
through the API a subject, 10 devices, one session per device and, per case, one trial per
device. 10 device clients then PUT chunks concurrently, each one at a time as a device does
(the next chunk after the acknowledgement of the last), with the four columns a device
streams (angle, GRF, velocity, FSM mode). A case is a body format (JSON or the binary EXO1
layout) and a chunk size (a device rate × a chunk length: 0.1 s chunks as the device client
sends while streaming, 1 s, 2 s). The clients run on asyncio in ``--client-processes``
processes, with a lean HTTP/1.1 client by default (``--client httpx`` for httpx, which
costs ten times the CPU); the CPU time of the server and of the clients is measured, so
that the table shows which side was busy. A refused chunk (429/503) is re-sent after
``Retry-After`` and counted; latencies are those of the answered attempts.

Afterwards every trial is read back (``GET /trials/{id}``): each chunk must be stored
exactly once (``chunk_count`` = chunks sent, no gap, ``sample_count`` = samples sent), and
every answer must have been 201.

``.venv/bin/python benchmarks/bench_ingest.py`` (``--quick`` for a short run). Results
with the machine they ran on go into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import platform
import shutil
import struct
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from exotune.core.sim import draw_subject, simulate_trial
from live_server import running_server
from machine import cpu_model, process_cpu_s

API = "/api/v1"
ADMIN_EMAIL = "bench-admin@clinic.example"
ADMIN_PASSWORD = "quiet orchard lantern"
N_DEVICES = 10
TARGET_SAMPLES_PER_S = 250_000


@dataclass(frozen=True)
class Case:
    """One measured configuration: body format and chunk size (1 s of samples at a rate)."""

    body: str  # "json" or "binary"
    sample_rate_hz: float
    chunk_s: float = 1.0

    @property
    def samples_per_chunk(self) -> int:
        """Samples in one chunk."""
        return round(self.sample_rate_hz * self.chunk_s)

    @property
    def name(self) -> str:
        """A short label for the table."""
        return (
            f"{self.body} {self.samples_per_chunk} samples "
            f"({self.sample_rate_hz:g} Hz × {self.chunk_s:g} s)"
        )


@dataclass
class DeviceResult:
    """What one device client saw."""

    latencies_s: list[float] = field(default_factory=list)
    statuses: dict[int, int] = field(default_factory=dict)
    refused: int = 0
    refused_by: dict[str, int] = field(default_factory=dict)  # "503 The server is busy: …"
    errors: list[str] = field(default_factory=list)
    max_late_s: float = 0.0  # paced sending: the latest a chunk went out after its due time


# --- bodies -------------------------------------------------------------------------------


def device_signals(sample_rate_hz: float, seed: int) -> dict[str, np.ndarray]:
    """A simulated trial's angle, GRF, velocity and mode codes (what a device streams)."""
    rng = np.random.default_rng(seed)
    subject = draw_subject(rng, code=f"SIM-{seed}", exo_model="ewalk", profile="typical")
    trial = simulate_trial(subject, rng, sample_rate_hz=sample_rate_hz).trial
    angle = trial.thigh_angle_deg.astype(np.float32)
    mode = np.zeros(len(angle), dtype=np.int8) if trial.mode is None else trial.mode
    return {
        "thigh_angle_deg": angle,
        "grf": trial.grf.astype(np.float32),
        "thigh_velocity_deg_s": (np.gradient(angle) * sample_rate_hz).astype(np.float32),
        "fsm_mode": mode.astype(np.int8),
    }


MODE_NAMES = {-1: None, 0: "walk", 1: "sit", 2: "stair_ascent", 3: "stair_descent"}


def chunk_body(case: Case, signals: dict[str, np.ndarray], seq: int, t_start: float) -> bytes:
    """The body of chunk ``seq``: the next ``samples_per_chunk`` samples (wrapping around)."""
    n = case.samples_per_chunk
    total = len(signals["grf"])
    index = (np.arange(n) + seq * n) % total
    t0 = t_start + seq * case.chunk_s
    angle, grf = signals["thigh_angle_deg"][index], signals["grf"][index]
    velocity, modes = signals["thigh_velocity_deg_s"][index], signals["fsm_mode"][index]
    if case.body == "binary":
        header = struct.pack("<4sIddB", b"EXO1", n, t0, case.sample_rate_hz, 0x03)
        return b"".join(
            (header, angle.tobytes(), grf.tobytes(), velocity.tobytes(), modes.tobytes())
        )
    # A device prints its float32 readings with the digits they carry.
    return json.dumps(
        {
            "t0": t0,
            "sample_rate_hz": case.sample_rate_hz,
            "thigh_angle_deg": [round(float(v), 4) for v in angle],
            "grf": [round(float(v), 2) for v in grf],
            "thigh_velocity_deg_s": [round(float(v), 3) for v in velocity],
            "fsm_mode": [MODE_NAMES[int(c)] for c in modes],
        },
        separators=(",", ":"),
    ).encode()


# --- the device clients (run in child processes) ------------------------------------------

Answer = tuple[int, str | None, str]  # status, Retry-After, body


class LeanClient:
    """HTTP/1.1 over one keep-alive asyncio connection: PUT with a body, read the answer.

    httpx costs about 2 ms of CPU per request on this machine, taken from the two cores
    the server runs on; this client costs a tenth of that (compare with ``--client httpx``).
    """

    def __init__(self, base_url: str) -> None:
        host, port = base_url.removeprefix("http://").split(":")
        self.host, self.port = host, int(port)
        self._streams: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None = None

    async def put(self, url: str, body: bytes, headers: dict[str, str]) -> Answer:
        """Send one PUT and read its answer (reconnecting if the server closed)."""
        lines = [f"PUT {url} HTTP/1.1", f"Host: {self.host}", f"Content-Length: {len(body)}"]
        lines += [f"{name}: {value}" for name, value in headers.items()]
        request = ("\r\n".join(lines) + "\r\n\r\n").encode("latin-1") + body
        while True:
            reused = self._streams is not None
            if self._streams is None:
                self._streams = await asyncio.open_connection(self.host, self.port)
            reader, writer = self._streams
            writer.write(request)
            try:
                status_line = await reader.readline()
            except ConnectionResetError:
                status_line = b""
            if status_line or not reused:
                break
            # The server closed the kept-alive connection while it was idle (uvicorn does
            # after 5 s) before reading this request: send it again on a new connection.
            await self.aclose()
        status = int(status_line.split()[1])
        answer_headers = {}
        while (line := await reader.readline()) not in (b"\r\n", b""):
            name, _, value = line.decode("latin-1").partition(":")
            answer_headers[name.strip().lower()] = value.strip()
        text = (await reader.readexactly(int(answer_headers.get("content-length", "0")))).decode()
        if answer_headers.get("connection") == "close":
            await self.aclose()
        return status, answer_headers.get("retry-after"), text

    async def aclose(self) -> None:
        """Close the connection."""
        if self._streams is not None:
            self._streams[1].close()
            self._streams = None


class HttpxClient:
    """The same interface over ``httpx.AsyncClient`` (one connection)."""

    def __init__(self, base_url: str) -> None:
        limits = httpx.Limits(max_connections=1, max_keepalive_connections=1)
        self._client = httpx.AsyncClient(base_url=base_url, limits=limits, timeout=60.0)

    async def put(self, url: str, body: bytes, headers: dict[str, str]) -> Answer:
        """Send one PUT and read its answer."""
        response = await self._client.put(url, content=body, headers=headers)
        return response.status_code, response.headers.get("Retry-After"), response.text

    async def aclose(self) -> None:
        """Close the connection."""
        await self._client.aclose()


CLIENTS = {"lean": LeanClient, "httpx": HttpxClient}


async def _put(
    client: LeanClient | HttpxClient,
    url: str,
    body: bytes,
    headers: dict[str, str],
    out: DeviceResult,
) -> None:
    """PUT one chunk as a device does: re-sent after Retry-After while refused (429/503)."""
    while True:
        started = time.perf_counter()
        try:
            status, retry_after, text = await client.put(url, body, headers)
        except (OSError, asyncio.IncompleteReadError, httpx.HTTPError) as exc:
            out.errors.append(f"{url}: {exc!r}")
            return
        if status in (429, 503):
            out.refused += 1
            why = f"{status} {text[:60]}"
            out.refused_by[why] = out.refused_by.get(why, 0) + 1
            await asyncio.sleep(float(retry_after or "1"))
            continue
        out.latencies_s.append(time.perf_counter() - started)
        out.statuses[status] = out.statuses.get(status, 0) + 1
        if status != 201:
            out.errors.append(f"{url}: {status} {text[:200]}")
        return


async def _devices(
    base_url: str,
    client_kind: str,
    case: Case,
    devices: list[tuple[str, int]],
    n_chunks: int,
    barrier: Any,
    period_s: float | None = None,
) -> tuple[list[DeviceResult], float, float, float]:
    """Warm up (seq 0), wait for the other processes, then send seqs 1..n_chunks per device.

    With ``period_s`` a device sends chunk k at its own t0 + k·period_s (t0 spread over one
    period across the devices) or, when the last answer came later than that, at once: a
    device streaming in real time; without, each chunk right after the last one's answer.
    """
    media = "application/json" if case.body == "json" else "application/octet-stream"
    bodies = []
    for k, (_token, trial_id) in enumerate(devices):
        signals = device_signals(case.sample_rate_hz, seed=trial_id)
        t_start = 1.765e9 + 1000.0 * k
        bodies.append([chunk_body(case, signals, seq, t_start) for seq in range(n_chunks + 1)])
    headers = [{"Authorization": f"Bearer {token}", "Content-Type": media} for token, _ in devices]
    urls = [f"{API}/device/trials/{trial_id}/chunks" for _, trial_id in devices]
    results = [DeviceResult() for _ in devices]
    clients = [CLIENTS[client_kind](base_url) for _ in devices]

    async def one_device(
        i: int, seqs: range, out: DeviceResult, period_s: float | None = None
    ) -> None:
        loop = asyncio.get_running_loop()
        phase = 0.0 if period_s is None else period_s * ((devices[i][1] * 0.618034) % 1.0)
        start = loop.time() + phase
        for k, seq in enumerate(seqs):
            if period_s is not None:
                late_s = loop.time() - (start + k * period_s)
                if late_s < 0:
                    await asyncio.sleep(-late_s)
                out.max_late_s = max(out.max_late_s, late_s)
            await _put(clients[i], f"{urls[i]}/{seq}", bodies[i][seq], headers[i], out)

    try:
        warm = [DeviceResult() for _ in devices]
        await asyncio.gather(*(one_device(i, range(1), warm[i]) for i in range(len(devices))))
        for w, r in zip(warm, results, strict=True):
            r.errors.extend(w.errors)
        await asyncio.get_running_loop().run_in_executor(None, barrier.wait)
        cpu0, t0 = time.process_time(), time.monotonic()
        await asyncio.gather(
            *(
                one_device(i, range(1, n_chunks + 1), results[i], period_s)
                for i in range(len(devices))
            )
        )
        t1, cpu1 = time.monotonic(), time.process_time()
    finally:
        for client in clients:
            await client.aclose()
    return results, t0, t1, cpu1 - cpu0


def _client_process(
    base_url: str,
    client_kind: str,
    case: Case,
    devices: list[tuple[str, int]],
    n_chunks: int,
    barrier: Any,
    queue: Any,
    period_s: float | None = None,
) -> None:
    queue.put(
        asyncio.run(_devices(base_url, client_kind, case, devices, n_chunks, barrier, period_s))
    )


# --- the server ---------------------------------------------------------------------------


@contextmanager
def ingest_server(data_dir: Path) -> Iterator[tuple[str, int]]:
    """The server under test; yields (url, pid)."""
    # The per-device rate limit is lifted: the devices here send as fast as the server
    # answers, which is the point; the in-flight limit keeps its default.
    env = os.environ | {"EXOTUNE_INGEST_MAX_CHUNKS_PER_S_PER_DEVICE": "100000"}
    with running_server(data_dir, env, admin=(ADMIN_EMAIL, ADMIN_PASSWORD)) as served:
        yield served


def _ok(response: httpx.Response) -> Any:
    if response.status_code >= 300:
        raise SystemExit(f"{response.request.method} {response.request.url}: {response.text}")
    return response.json()


def register_devices(
    api: httpx.Client, n_devices: int
) -> tuple[dict[str, str], list[tuple[str, int]]]:
    """Log in as the admin; create a subject, the devices and one session per device."""
    token = _ok(
        api.post(f"{API}/auth/token", data={"username": ADMIN_EMAIL, "password": ADMIN_PASSWORD})
    )["access_token"]
    admin = {"Authorization": f"Bearer {token}"}
    subject = _ok(
        api.post(f"{API}/subjects", json={"code": "S-BENCH", "exo_model": "ewalk"}, headers=admin)
    )
    devices = []
    for k in range(n_devices):
        device = _ok(
            api.post(
                f"{API}/devices",
                json={"serial": f"EW-B{k:02d}", "exo_model": "ewalk"},
                headers=admin,
            )
        )
        session = _ok(
            api.post(
                f"{API}/sessions",
                json={"subject_id": subject["id"], "device_id": device["id"]},
                headers=admin,
            )
        )
        devices.append((device["token"], session["id"]))
    return admin, devices


def start_trials(api: httpx.Client, admin: dict[str, str], sessions: list[int]) -> list[int]:
    """A new recording trial in each session."""
    return [_ok(api.post(f"{API}/sessions/{s}/trials", headers=admin))["id"] for s in sessions]


def stored_exactly_once(
    api: httpx.Client, admin: dict[str, str], trial_ids: list[int], n_chunks: int, n_samples: int
) -> list[str]:
    """Problems found when reading the trials back (empty: each chunk stored once)."""
    problems = []
    for trial_id in trial_ids:
        meta = _ok(api.get(f"{API}/trials/{trial_id}", headers=admin))
        want = {
            "chunk_count": n_chunks,
            "sample_count": n_chunks * n_samples,
            "missing_seqs": [],
            "received_seqs": [{"first": 0, "last": n_chunks - 1}],
        }
        got = {key: meta[key] for key in want}
        if got != want:
            problems.append(f"trial {trial_id}: {got} != {want}")
    return problems


# --- one case -----------------------------------------------------------------------------

CpuMeter = Callable[[], dict[int, float]]  # CPU seconds so far of each process measured


def pid_meter(pid: int, read: Callable[[int], float] = process_cpu_s) -> CpuMeter:
    """The meter of one process (``read=machine.tree_cpu_s``: with its descendants)."""
    return lambda: {pid: read(pid)}


def cpu_used_s(before: Mapping[int, float], after: Mapping[int, float]) -> float:
    """CPU seconds between two readings of a meter (a process that ended is not counted)."""
    return sum(cpu_s - before.get(pid, 0.0) for pid, cpu_s in after.items())


@dataclass
class CaseResult:
    """The numbers of one case."""

    case: Case
    chunks: int
    seconds: float
    latencies_s: np.ndarray
    refused: int
    errors: list[str]
    server_cpu_s: float
    client_cpu_s: float
    other_cpu_s: dict[str, float] = field(default_factory=dict)  # Bench.other_cpu's meters
    max_late_s: float = 0.0
    refused_by: dict[str, int] = field(default_factory=dict)

    @property
    def samples_per_s(self) -> float:
        """Samples stored per second of wall time."""
        return self.chunks * self.case.samples_per_chunk / self.seconds


@dataclass(frozen=True)
class Bench:
    """The running server, its admin, the devices' sessions and how the clients run."""

    base_url: str
    server_cpu: CpuMeter
    api: httpx.Client
    admin: dict[str, str]
    sessions: list[tuple[str, int]]  # (device token, session id)
    client_kind: str
    n_processes: int
    other_cpu: Mapping[str, CpuMeter] = field(default_factory=dict)  # measured with the server


def run_case(
    bench: Bench, case: Case, n_chunks: int, *, period_s: float | None = None
) -> CaseResult:
    """Send ``n_chunks`` (after one warm-up chunk) from every device; read the trials back.

    ``period_s``: the devices stream in real time, one chunk per period (see ``_devices``).
    """
    api, admin = bench.api, bench.admin
    trial_ids = start_trials(api, admin, [s for _, s in bench.sessions])
    devices = [(t, trial_id) for (t, _), trial_id in zip(bench.sessions, trial_ids, strict=True)]
    groups = [devices[p :: bench.n_processes] for p in range(bench.n_processes)]
    context = mp.get_context("spawn")
    barrier = context.Barrier(bench.n_processes + 1)
    queue = context.Queue()
    workers = [
        context.Process(
            target=_client_process,
            args=(
                bench.base_url,
                bench.client_kind,
                case,
                group,
                n_chunks,
                barrier,
                queue,
                period_s,
            ),
        )
        for group in groups
    ]
    for worker in workers:
        worker.start()
    barrier.wait()  # every client has warmed up
    meters = {"server": bench.server_cpu} | dict(bench.other_cpu)
    before = {name: meter() for name, meter in meters.items()}
    outcomes = [queue.get() for _ in workers]
    used_s = {name: cpu_used_s(before[name], meter()) for name, meter in meters.items()}
    for worker in workers:
        worker.join()
    results = [r for outcome in outcomes for r in outcome[0]]
    seconds = max(o[2] for o in outcomes) - min(o[1] for o in outcomes)
    errors = [e for r in results for e in r.errors]
    errors += stored_exactly_once(api, admin, trial_ids, n_chunks + 1, case.samples_per_chunk)
    return CaseResult(
        case=case,
        chunks=sum(sum(r.statuses.values()) for r in results),
        seconds=seconds,
        latencies_s=np.array([x for r in results for x in r.latencies_s]),
        refused=sum(r.refused for r in results),
        errors=errors,
        server_cpu_s=used_s.pop("server"),
        client_cpu_s=sum(o[3] for o in outcomes),
        other_cpu_s=used_s,
        max_late_s=max(r.max_late_s for r in results),
        refused_by=dict(sum((Counter(r.refused_by) for r in results), Counter())),
    )


def print_table(results: list[CaseResult]) -> None:
    """The results, one line per case, then the JSON/binary ratios."""
    print(
        f"{'case':<40}{'chunks':>7}{'samples/s':>11}{'chunks/s':>10}"
        f"{'p50 ms':>8}{'p95 ms':>8}{'p99 ms':>8}{'refused':>8}{'errors':>7}"
        f"{'server CPU':>11}{'client CPU':>11}{'server ms/chunk':>16}"
    )
    for r in results:
        p50, p95, p99 = np.percentile(r.latencies_s * 1e3, [50, 95, 99])
        print(
            f"{r.case.name:<40}{r.chunks:>7}{r.samples_per_s:>11,.0f}{r.chunks / r.seconds:>10.0f}"
            f"{p50:>8.1f}{p95:>8.1f}{p99:>8.1f}{r.refused:>8}{len(r.errors):>7}"
            f"{r.server_cpu_s / r.seconds:>10.0%} {r.client_cpu_s / r.seconds:>10.0%}"
            f"{r.server_cpu_s / r.chunks * 1e3:>16.2f}"
        )
    by_key = {(r.case.body, r.case.samples_per_chunk): r for r in results}
    for (body, n), binary in by_key.items():
        json_ = by_key.get(("json", n))
        if body == "binary" and json_ is not None:
            p99_ratio = np.percentile(binary.latencies_s, 99) / np.percentile(json_.latencies_s, 99)
            print(
                f"binary / JSON at {n} samples per chunk: "
                f"{binary.samples_per_s / json_.samples_per_s:.2f}x samples/s, "
                f"{p99_ratio:.2f}x p99 latency"
            )
    for r in results:
        for error in r.errors[:5]:
            print(f"error ({r.case.name}): {error}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a short run (30 chunks per device)")
    parser.add_argument("--chunks", type=int, default=None, help="chunks per device and case")
    parser.add_argument(
        "--cases",
        default="500:0.1,100:1,500:1,500:2",
        help="device rate in Hz : chunk length in s, comma-separated",
    )
    parser.add_argument("--bodies", default="json,binary")
    parser.add_argument("--devices", type=int, default=N_DEVICES)
    parser.add_argument("--client-processes", type=int, default=2)
    parser.add_argument(
        "--client", choices=sorted(CLIENTS), default="lean", help="the devices' HTTP client"
    )
    parser.add_argument(
        "--keep", action="store_true", help="keep the data directory (for inspection)"
    )
    args = parser.parse_args()
    n_chunks = args.chunks or (30 if args.quick else 300)
    cases = [
        Case(body, float(rate), float(chunk_s))
        for rate, chunk_s in (case.split(":") for case in args.cases.split(","))
        for body in args.bodies.split(",")
    ]
    print(
        f"machine: {platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}; {args.devices} devices, {n_chunks} chunks each "
        f"per case, {args.client} client in {args.client_processes} processes, "
        "one server process"
    )
    data_dir = Path(tempfile.mkdtemp(prefix="exotune-bench-"))
    try:
        with (
            ingest_server(data_dir) as (base_url, pid),
            httpx.Client(base_url=base_url, timeout=60.0) as api,
        ):
            admin, sessions = register_devices(api, args.devices)
            bench = Bench(
                base_url, pid_meter(pid), api, admin, sessions, args.client, args.client_processes
            )
            results = [run_case(bench, case, n_chunks) for case in cases]
    finally:
        if args.keep:
            print(f"data directory kept: {data_dir}")
        else:
            shutil.rmtree(data_dir, ignore_errors=True)
    print_table(results)
    best = max(r.samples_per_s for r in results)
    print(f"target ≥ {TARGET_SAMPLES_PER_S:,} samples/s: best case {best:,.0f}")
    if any(r.errors for r in results):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
