"""Benchmark: fan-out across two API processes over Redis (``EXOTUNE_REDIS_URL``).

Starts two ``exotune serve`` processes, A and B, on one SQLite file and one Redis (the
machine's, ``--redis``). Through A it makes a clinician, a subject, a device, a session and a
recording trial; WebSockets on A and on B watch the trial. Then:

- **live**: the device PUTs chunks to A (JSON, 50 samples, one after the other at
  ``--rate`` per second); for each, the time from just before the PUT to the chunk message
  arriving on A's socket (in-process) and on B's (through Redis);
- **twin**: a device long-polls B (``wait=30``) while a clinician approves a new threshold
  set on A; the time from just before the approval to the long-poll's answer. Run once with
  Redis and once with a second pair of processes without it (B then notices at its next
  database re-check, every 1 s).

``.venv/bin/python benchmarks/bench_redis_fanout.py`` (``--quick``: 50 chunks, 5 approvals).
Results, with the machine they ran on, go into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import Any

import httpx
from websockets.sync.client import ClientConnection, connect

from live_server import exotune_command, free_port
from machine import cpu_model

API = "/api/v1"
PASSWORD = "quiet orchard lantern"
ADMIN = "bench-admin@clinic.example"
CLINICIAN = "bench-clin@clinic.example"


def _ok(response: httpx.Response) -> Any:
    if response.status_code >= 300:
        raise SystemExit(f"{response.request.method} {response.request.url}: {response.text}")
    return response.json()


@contextmanager
def _serve(data_dir: Path, env: dict[str, str]) -> Iterator[httpx.Client]:
    """``exotune serve`` on a free port until it answers /readyz."""
    port = free_port()
    log_path = data_dir.parent / f"serve-{port}.log"
    with log_path.open("w") as log:
        server = subprocess.Popen(
            [exotune_command(), "serve", "--port", str(port)],
            env=env | {"EXOTUNE_DATA_DIR": str(data_dir)},
            stdout=log,
            stderr=log,
        )
    client = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=60)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                if client.get("/readyz").status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"the server did not start:\n{log_path.read_text()}")
            time.sleep(0.1)
        yield client
    finally:
        client.close()
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


def _token(client: httpx.Client, email: str) -> dict[str, str]:
    body = _ok(client.post(f"{API}/auth/token", data={"username": email, "password": PASSWORD}))
    return {"Authorization": f"Bearer {body['access_token']}"}


def _world(a: httpx.Client, serial: str) -> dict[str, Any]:
    """Clinician, subject, device, session and a recording trial, made through A."""
    admin = _token(a, ADMIN)
    if a.post(f"{API}/auth/token", data={"username": CLINICIAN, "password": PASSWORD}).is_error:
        body = {"email": CLINICIAN, "role": "clinician", "password": PASSWORD}
        _ok(a.post(f"{API}/users", json=body, headers=admin))
    clinician = _token(a, CLINICIAN)
    subject = _ok(
        a.post(f"{API}/subjects", json={"code": f"B-{serial}", "exo_model": "ewalk"},
               headers=clinician)
    )  # fmt: skip
    device = _ok(
        a.post(f"{API}/devices", json={"serial": serial, "exo_model": "ewalk"}, headers=admin)
    )
    visit = _ok(
        a.post(f"{API}/sessions", json={"subject_id": subject["id"], "device_id": device["id"]},
               headers=clinician)
    )  # fmt: skip
    trial = _ok(a.post(f"{API}/sessions/{visit['id']}/trials", headers=clinician))
    return {
        "clinician": clinician,
        "device": {"Authorization": f"Bearer {device['token']}"},
        "subject_id": subject["id"],
        "trial_id": trial["id"],
    }


@contextmanager
def _socket(client: httpx.Client, w: dict[str, Any]) -> Iterator[ClientConnection]:
    url = str(client.base_url).replace("http://", "ws://") + f"{API}/trials/{w['trial_id']}/live"
    with connect(url, additional_headers=w["clinician"]) as ws:
        assert json.loads(ws.recv(timeout=10))["type"] == "hello"
        yield ws


def _arrival(ws: ClientConnection, seq: int) -> float:
    while True:
        message = json.loads(ws.recv(timeout=10))
        if message["type"] == "chunk" and message["seq"] == seq:
            return time.perf_counter()


def _live(
    a: httpx.Client, b: httpx.Client, w: dict[str, Any], chunks: int, rate: float
) -> dict[str, list[float]]:
    local: list[float] = []
    remote: list[float] = []
    put: list[float] = []
    with _socket(a, w) as at_a, _socket(b, w) as at_b:
        for seq in range(chunks):
            body = {
                "t0": 1_765_000_000.0 + seq * 0.1,
                "sample_rate_hz": 500.0,
                "thigh_angle_deg": [10.0 + i / 50 for i in range(50)],
                "grf": [0.5] * 50,
            }
            started = time.perf_counter()
            _ok(a.put(f"{API}/device/trials/{w['trial_id']}/chunks/{seq}", json=body,
                      headers=w["device"]))  # fmt: skip
            put.append(time.perf_counter() - started)
            local.append(_arrival(at_a, seq) - started)
            remote.append(_arrival(at_b, seq) - started)
            time.sleep(max(0.0, 1 / rate - (time.perf_counter() - started)))
    return {"PUT round trip": put, "PUT → message on A": local, "PUT → message on B": remote}


def _poll(b: httpx.Client, w: dict[str, Any], held: str, answer: list[tuple[int, float]]) -> None:
    response = b.get(f"{API}/device/state", params={"wait": 30},
                     headers=w["device"] | {"If-None-Match": held})  # fmt: skip
    answer.append((response.status_code, time.perf_counter()))


def _twin(
    a: httpx.Client, b: httpx.Client, w: dict[str, Any], approvals: int
) -> tuple[list[float], list[float]]:
    """Per approval: its round trip, and from its answer to the long-poll's answer."""
    round_trips: list[float] = []
    woke: list[float] = []
    for k in range(approvals):
        held = b.get(f"{API}/device/state", headers=w["device"]).headers["ETag"]
        proposed = _ok(
            a.post(f"{API}/subjects/{w['subject_id']}/threshold-sets",
                   json={"thresholds": {"W-SD": 8.0 + k * 0.1}}, headers=w["clinician"])
        )  # fmt: skip
        listed = a.get(f"{API}/subjects/{w['subject_id']}/threshold-sets", headers=w["clinician"])
        answer: list[tuple[int, float]] = []
        thread = threading.Thread(target=_poll, args=(b, w, held, answer))
        thread.start()
        time.sleep(0.3 + (0.137 * k) % 1.0)  # waiting on B; a spread of re-check phases
        started = time.perf_counter()
        _ok(
            a.post(f"{API}/threshold-sets/{proposed['id']}/approve",
                   json={"password": PASSWORD, "meaning": "approved for use",
                         "approve_despite": proposed["metrics"].get("approve_despite") or []},
                   headers=w["clinician"] | {"If-Match": listed.headers["ETag"]})
        )  # fmt: skip
        answered = time.perf_counter()
        thread.join()
        ((status, at),) = answer
        if status != 200:
            raise SystemExit(f"the long-poll answered {status}")
        round_trips.append(answered - started)
        woke.append(at - answered)
    return round_trips, woke


def _summary(name: str, values_s: list[float]) -> str:
    ms = sorted(v * 1000 for v in values_s)
    p95 = ms[min(len(ms) - 1, int(0.95 * len(ms)))]
    return f"| {name} | {len(ms)} | {statistics.median(ms):.1f} | {p95:.1f} | {ms[-1]:.1f} |"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--chunks", type=int, default=300)
    parser.add_argument("--approvals", type=int, default=20)
    parser.add_argument("--rate", type=float, default=10.0, help="chunks per second")
    parser.add_argument("--redis", default="redis://127.0.0.1:6379/0")
    args = parser.parse_args()
    chunks, approvals = (50, 5) if args.quick else (args.chunks, args.approvals)
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.machine()}, "
          f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load {os.getloadavg()[0]:.1f}")  # fmt: skip
    base = {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}
    base["EXOTUNE_ALLOW_SELF_APPROVAL"] = "true"  # one clinician proposes and signs
    rows = []
    with tempfile.TemporaryDirectory(prefix="exotune-fanout-") as tmp:
        data = Path(tmp) / "data"
        data.mkdir()
        env = base | {"EXOTUNE_DATA_DIR": str(data)}
        subprocess.run([exotune_command(), "db", "upgrade"], env=env, check=True,
                       capture_output=True)  # fmt: skip
        subprocess.run([exotune_command(), "users", "create", "--email", ADMIN, "--role",
                        "admin"], env=env, input=PASSWORD + "\n", text=True, check=True,
                       capture_output=True)  # fmt: skip
        for redis_url in (args.redis, None):
            extra = {"EXOTUNE_REDIS_URL": redis_url} if redis_url else {}
            with ExitStack() as stack:
                a = stack.enter_context(_serve(data, env | extra))
                b = stack.enter_context(_serve(data, env | extra))
                w = _world(a, f"BF-{'R' if redis_url else 'N'}-{int(time.time())}")
                if redis_url:
                    for name, values in _live(a, b, w, chunks, args.rate).items():
                        rows.append(_summary(name, values))
                label = "with Redis" if redis_url else "without Redis (1 s re-check)"
                round_trips, woke = _twin(a, b, w, approvals)
                rows.append(_summary(f"approval round trip on A, {label}", round_trips))
                rows.append(_summary(f"approval answered → long-poll on B answers, {label}",
                                     woke))  # fmt: skip
            print(f"load {os.getloadavg()[0]:.1f}")
    print("| measure (ms) | n | p50 | p95 | max |\n|---|---:|---:|---:|---:|")
    print("\n".join(rows))


if __name__ == "__main__":
    sys.exit(main())
