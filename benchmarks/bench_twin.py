"""Benchmark: ``GET /device/state`` (the twin poll) against its ceilings, with wrk (issue 21).

In one run, on one machine, each for ``--seconds`` at 1 and at ``--connections``
connections (wrk, one thread, ``--latency``):

- ``bare``: a FastAPI app of one ``async def`` endpoint returning a small JSON object, under
  uvicorn as ``exotune serve`` runs it (the ceiling: what the framework and server cost);
- ``healthz``: ``GET /healthz`` of the real ``exotune serve`` (its middleware, no database);
- ``state 200``: ``GET /api/v1/device/state`` of ``--devices`` devices in turn, each in an
  open session (its signed threshold document: the subject's Table I defaults), without
  ``If-None-Match``;
- ``state 304``: the same with ``If-None-Match`` of each device's ETag (what a polling device
  sends).

The server is ``exotune serve`` (one process) on embedded SQLite in a temporary data
directory, or on PostgreSQL with ``--postgres URL`` (a new database on that server, dropped
afterwards). Ratios are to ``bare`` in the same run.

``.venv/bin/python benchmarks/bench_twin.py`` (``--quick``: 3 s per figure). Results with
the machine they ran on go into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path

import httpx

from live_server import exotune_command, free_port, postgres_database, running_server
from machine import cpu_model

API = "/api/v1"
ADMIN = ("bench-admin@clinic.example", "quiet orchard lantern one")
CLINICIAN = ("bench-clinician@clinic.example", "quiet orchard lantern two")

BARE_APP = textwrap.dedent(
    """
    from fastapi import FastAPI
    app = FastAPI()

    @app.get("/hello")
    async def hello():
        return {"status": "ok"}
    """
)


@dataclass(frozen=True)
class Figure:
    """One wrk run: requests per second, latency percentiles (ms), non-2xx/3xx answers."""

    name: str
    connections: int
    rps: float
    p50_ms: float
    p99_ms: float
    errors: int


def _ok(response: httpx.Response) -> dict[str, object]:
    if response.status_code >= 400:
        raise SystemExit(f"{response.request.url}: {response.status_code} {response.text}")
    found: dict[str, object] = response.json()
    return found


def _login(api: httpx.Client, account: tuple[str, str]) -> dict[str, str]:
    form = {"username": account[0], "password": account[1]}
    token = _ok(api.post(f"{API}/auth/token", data=form))["access_token"]
    return {"Authorization": f"Bearer {token}"}


def provision(url: str, n_devices: int) -> list[tuple[str, str]]:
    """Devices, each in an open session of a new subject: (token, ETag) of each.

    The subjects have no approved set, so each document is the subject's signed Table I
    defaults (version 0): built and signed like an approved set's (the same queries, one
    signature).
    """
    with httpx.Client(base_url=url, timeout=30) as api:
        admin = _login(api, ADMIN)
        user = {"email": CLINICIAN[0], "role": "clinician", "password": CLINICIAN[1]}
        _ok(api.post(f"{API}/users", json=user, headers=admin))
        clinician = _login(api, CLINICIAN)
        held = []
        for k in range(n_devices):
            code = {"code": f"SB-TWIN-{k:03d}", "exo_model": "ewalk"}
            subject = _ok(api.post(f"{API}/subjects", json=code, headers=clinician))
            serial = {"serial": f"EW-TWIN-{k:03d}", "exo_model": "ewalk"}
            device = _ok(api.post(f"{API}/devices", json=serial, headers=admin))
            body = {"subject_id": subject["id"], "device_id": device["id"]}
            _ok(api.post(f"{API}/sessions", json=body, headers=clinician))
            token = str(device["token"])
            state = api.get(f"{API}/device/state", headers={"Authorization": f"Bearer {token}"})
            state.raise_for_status()
            held.append((token, state.headers["ETag"]))
        print(f"  provisioned: {n_devices} devices, each in a session (desired set version 0)")
        return held


#: wrk's requests: each the next device's, round robin (one caller has at most
#: api_max_inflight_per_caller requests in hand; one device per connection is the real case).
LUA = """
local devices = {%s}
local i = 0
request = function()
  i = i %% #devices + 1
  local d = devices[i]
  local headers = {["Authorization"] = "Bearer " .. d[1]}
  if d[2] ~= "" then headers["If-None-Match"] = d[2] end
  return wrk.format("GET", "%s", headers)
end
"""


def lua_script(workdir: Path, name: str, path: str, devices: list[tuple[str, str]]) -> Path:
    """A wrk script sending ``path`` as each device in turn (ETag "" for none)."""
    rows = ", ".join(f'{{"{token}", {json.dumps(etag)}}}' for token, etag in devices)
    script = workdir / f"{name}.lua"
    script.write_text(LUA % (rows, path), encoding="utf-8")
    return script


_LATENCY = re.compile(r"^\s+(50|99)(?:\.000)?%\s+([\d.]+)(us|ms|s)\s*$", re.MULTILINE)
_UNIT_MS = {"us": 1e-3, "ms": 1.0, "s": 1e3}


def wrk(
    name: str,
    url: str,
    *,
    connections: int,
    seconds: float,
    headers: dict[str, str] | None = None,
    script: Path | None = None,
) -> Figure:
    """One wrk run against ``url`` (with ``script``: the requests it makes)."""
    words = ["wrk", "-t1", f"-c{connections}", f"-d{seconds:g}s", "--latency", "--timeout", "5s"]
    if script is not None:
        words += ["-s", str(script)]
    headers = headers or {}
    for key, value in headers.items():
        words += ["-H", f"{key}: {value}"]
    out = subprocess.run([*words, url], capture_output=True, text=True, check=True).stdout
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))  # type: ignore[union-attr]
    latency = {int(p): float(v) * _UNIT_MS[u] for p, v, u in _LATENCY.findall(out)}
    bad = re.search(r"Non-2xx or 3xx responses:\s+(\d+)", out)
    errors = int(bad.group(1)) if bad else 0
    return Figure(
        name, connections, rps, latency.get(50, float("nan")), latency.get(99, float("nan")), errors
    )


@contextmanager
def bare_server(workdir: Path) -> Iterator[str]:
    """The bare FastAPI app under uvicorn (one process) on a free port."""
    (workdir / "bare_app.py").write_text(BARE_APP, encoding="utf-8")
    port = free_port()
    server = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "uvicorn",
            "bare_app:app",
            "--port",
            str(port),
            "--log-level",
            "warning",
            "--no-server-header",
        ],
        cwd=workdir,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(200):
            try:
                httpx.get(url + "/hello", timeout=1.0)
                break
            except httpx.HTTPError:
                time.sleep(0.05)
        yield url
    finally:
        server.terminate()
        server.wait(timeout=30)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--connections", type=int, default=16)
    parser.add_argument("--devices", type=int, default=100, help="polled in turn")
    parser.add_argument("--postgres", metavar="URL", help="an admin URL of a PostgreSQL server")
    parser.add_argument("--quick", action="store_true", help="3 s per figure")
    parser.add_argument(
        "--log-format",
        choices=("json", "text"),
        default="json",
        help="the server's EXOTUNE_LOG_FORMAT (json, as deploy/exotune.env.example has it)",
    )
    args = parser.parse_args()
    if shutil.which("wrk") is None:
        raise SystemExit("wrk is not installed (Debian: apt-get install wrk)")
    seconds = 3.0 if args.quick else args.seconds
    database = postgres_database(args.postgres) if args.postgres else nullcontext(None)
    print(
        f"# bench_twin on {cpu_model()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}, {datetime.now().astimezone():%Y-%m-%d %H:%M %Z}"
    )
    figures: list[Figure] = []
    with tempfile.TemporaryDirectory(prefix="exotune-bench-twin-") as tmp, database as db_url:
        workdir = Path(tmp)
        env = dict(os.environ) | {"EXOTUNE_LOG_FORMAT": args.log_format}
        if db_url is not None:
            env["EXOTUNE_DATABASE_URL"] = db_url
            subprocess.run([exotune_command(), "db", "upgrade"], env=env, check=True,
                           capture_output=True)  # fmt: skip
        print(
            f"  database: {'PostgreSQL' if db_url else 'SQLite (embedded)'}, "
            f"EXOTUNE_LOG_FORMAT={args.log_format}"
        )
        with bare_server(workdir) as bare:
            for c in (1, args.connections):
                figures.append(
                    wrk("bare", bare + "/hello", connections=c, seconds=seconds, headers={})
                )
        (workdir / "data").mkdir()
        with running_server(workdir / "data", env, admin=ADMIN) as (url, _pid):
            devices = provision(url, args.devices)
            path = API + "/device/state"
            full = lua_script(workdir, "full", path, [(token, "") for token, _ in devices])
            held = lua_script(workdir, "held", path, devices)
            for c in (1, args.connections):
                figures.append(wrk("healthz", url + "/healthz", connections=c, seconds=seconds))
                figures.append(
                    wrk("state 200", url + path, connections=c, seconds=seconds, script=full)
                )
                figures.append(
                    wrk("state 304", url + path, connections=c, seconds=seconds, script=held)
                )
    ceiling = {f.connections: f.rps for f in figures if f.name == "bare"}
    print("\n| figure | connections | req/s | p50 ms | p99 ms | errors | ratio to bare |")
    print("|---|---|---|---|---|---|---|")
    for f in figures:
        print(
            f"| {f.name} | {f.connections} | {f.rps:,.0f} | {f.p50_ms:.2f} | {f.p99_ms:.2f} "
            f"| {f.errors} | {f.rps / ceiling[f.connections]:.2f} |"
        )


if __name__ == "__main__":
    main()
