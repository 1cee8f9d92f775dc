"""Real parts for the fault suites: a server process, a lossy proxy, private PostgreSQL and MQTT.

Nothing here is a mock. ``ServerProcess`` is ``exotune serve`` (killed with SIGKILL when a
test says so); ``LossyProxy`` is a TCP proxy on loopback that understands just enough
HTTP/1.1 to drop the server's answer to chosen requests after the server sent it;
``PrivatePostgres`` and ``PrivateMosquitto`` are clusters and brokers of their own on free
ports, so restarting them never touches the services other tests share.

A fault that cannot be staged here (no ``mount``, no PostgreSQL binaries) is a skip with
the reason, and a failure under ``EXOTUNE_REQUIRE_FAULTS=1`` (``need``).
"""

from __future__ import annotations

import asyncio
import json
import os
import pwd
import shutil
import signal
import socket
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from api.test_live_server import EXOTUNE, PASSWORD, _cli, _env, _free_port
from api.trialdata import binary_chunk, bounds, json_chunk, simulated
from exotune.core.trial import Trial
from exotune.device.chunks import CONTENT_TYPE as BINARY_TYPE
from exotune.device.spool import Spool
from exotune.device.uploader import Outcome, Uploader
from exotune.server.settings import Settings

from .conftest import FULL

__all__ = ["EXOTUNE", "PASSWORD"]
API = "/api/v1"
REQUIRE_FAULTS = os.environ.get("EXOTUNE_REQUIRE_FAULTS") == "1"
ADMIN = "admin@clinic.example"
START_TIMEOUT_S = 120.0  # the machine is shared: a start can take a while under load


def need(problem: str | None, what: str) -> None:
    """Skip (fail under EXOTUNE_REQUIRE_FAULTS=1) when ``problem`` says a fault cannot be staged."""
    if problem is None:
        return
    message = f"{what} cannot be staged here: {problem}"
    if REQUIRE_FAULTS:
        pytest.fail(message + " (and EXOTUNE_REQUIRE_FAULTS=1)")
    pytest.skip(message)


def full_run_only_on_postgresql(settings: Settings) -> None:
    """Skip the PostgreSQL variant of a slow suite in the quick run (it runs in the full one)."""
    if settings.database_url is not None and not FULL:
        pytest.skip("PostgreSQL variant in the full run only (EXOTUNE_RELIABILITY=full)")


def wait_for(condition: Callable[[], object], timeout_s: float, what: str) -> None:
    """Poll ``condition`` until it is true; fail naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def ok(response: httpx.Response, status: int | tuple[int, ...] = (200, 201)) -> Any:
    """The JSON of a response with the expected status."""
    expected = (status,) if isinstance(status, int) else status
    assert response.status_code in expected, (response.request.url, response.text)
    return response.json()


# ----- the server ----------------------------------------------------------------------


class ServerProcess:
    """``exotune serve`` on one database and port; it can be killed and started again."""

    def __init__(self, settings: Settings, **env: str) -> None:
        self.env = _env(settings, _free_port()) | env
        self.url = f"http://127.0.0.1:{self.env['EXOTUNE_PORT']}"
        self.port = int(self.env["EXOTUNE_PORT"])
        self.log = settings.data_dir.parent / f"serve-{self.port}.log"
        self.process: subprocess.Popen[str] | None = None
        self.kills = 0

    def start(self) -> None:
        """Start it and wait until ``/readyz`` answers 200."""
        self.log.parent.mkdir(parents=True, exist_ok=True)
        with self.log.open("a") as out:
            self.process = subprocess.Popen(
                [EXOTUNE, "serve"], env=self.env, stdout=out, stderr=subprocess.STDOUT, text=True
            )
        deadline = time.monotonic() + START_TIMEOUT_S
        with httpx.Client(base_url=self.url, timeout=10) as client:
            while time.monotonic() < deadline:
                if self.process.poll() is not None:
                    raise AssertionError(f"exotune serve exited:\n{self.log.read_text()}")
                try:
                    if client.get("/readyz").status_code == 200:
                        return
                except httpx.TransportError:
                    pass
                time.sleep(0.05)
        raise AssertionError(f"exotune serve never became ready:\n{self.log.read_text()}")

    def kill(self) -> None:
        """SIGKILL: no shutdown, no flush, as a power cut stops it."""
        assert self.process is not None
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=60)
        self.kills += 1

    def stop(self) -> None:
        """SIGTERM and wait (a running process only)."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=60)

    def cli(self, *args: str, stdin: str = "") -> subprocess.CompletedProcess[str]:
        """``exotune ARGS`` on this server's database."""
        return _cli(self.env, *args, stdin=stdin)

    def verify_audit(self) -> str:
        """``exotune audit verify`` must pass; returns its output."""
        verified = self.cli("audit", "verify")
        assert verified.returncode == 0, verified.stdout + verified.stderr
        assert "chain intact" in verified.stdout, verified.stdout
        return verified.stdout


@dataclass
class Provisioned:
    """A device with a subject, a session of both, and a recording trial."""

    serial: str
    token: str
    device_id: int
    subject_id: int
    session_id: int
    trial_id: int

    @property
    def auth(self) -> dict[str, str]:
        """The device's Authorization header."""
        return {"Authorization": f"Bearer {self.token}"}


@dataclass
class Clinic:
    """A server with an admin account (who may also approve), and provisioning."""

    server: ServerProcess
    admin: dict[str, str] = field(default_factory=dict)

    def client(self, base_url: str | None = None) -> httpx.Client:
        """A client with the admin's token."""
        return httpx.Client(base_url=base_url or self.server.url, timeout=60, headers=self.admin)

    def log_in(self) -> None:
        """Get the admin a bearer token (again: after a restart the old one still works)."""
        with httpx.Client(base_url=self.server.url, timeout=60) as http:
            body = {"username": ADMIN, "password": PASSWORD}
            token = ok(http.post(f"{API}/auth/token", data=body))["access_token"]
        self.admin = {"Authorization": f"Bearer {token}"}

    def provision(self, serial: str, code: str) -> Provisioned:
        """A device, a subject, a session of both and a recording trial."""
        with self.client() as http:
            subject = ok(http.post(f"{API}/subjects", json={"code": code, "exo_model": "ewalk"}))
            device = ok(http.post(f"{API}/devices", json={"serial": serial, "exo_model": "ewalk"}))
            visit = ok(
                http.post(
                    f"{API}/sessions", json={"subject_id": subject["id"], "device_id": device["id"]}
                )
            )
            trial = ok(http.post(f"{API}/sessions/{visit['id']}/trials"))
        return Provisioned(
            serial, device["token"], device["id"], subject["id"], visit["id"], trial["id"]
        )

    def trial(self, trial_id: int) -> dict[str, Any]:
        """``GET /trials/{id}`` (chunk_count, sample_count, missing_seqs)."""
        with self.client() as http:
            return dict(ok(http.get(f"{API}/trials/{trial_id}")))

    def verify_audit(self) -> int:
        """``GET /audit/verify`` (what ``exotune audit verify`` checks) must pass; the entries."""
        with self.client() as http:
            report = ok(http.get(f"{API}/audit/verify"))
        assert report["ok"], report
        return int(report["entries"])

    def samples(self, trial_id: int) -> dict[str, Any]:
        """``GET /trials/{id}/samples``: every stored sample in seq order."""
        with self.client() as http:
            return dict(ok(http.get(f"{API}/trials/{trial_id}/samples")))


def new_clinic(settings: Settings, **env: str) -> Clinic:
    """A started server on ``settings`` (schema upgraded) with an admin logged in."""
    server = ServerProcess(settings, **env)
    if "EXOTUNE_DATABASE_URL" in server.env:  # production: upgrade before serving
        upgraded = server.cli("db", "upgrade")
        assert upgraded.returncode == 0, upgraded.stderr
    made = server.cli("users", "create", "--email", ADMIN, "--role", "admin", stdin=PASSWORD + "\n")
    assert made.returncode == 0, made.stderr
    server.start()
    clinic = Clinic(server)
    clinic.log_in()
    return clinic


@contextmanager
def running_clinic(settings: Settings, **env: str) -> Iterator[Clinic]:
    """``new_clinic`` stopped at the end (whatever the test did to it)."""
    clinic = new_clinic(settings, **env)
    try:
        yield clinic
    finally:
        clinic.server.stop()


# ----- what a device sends -------------------------------------------------------------


@dataclass(frozen=True)
class Chunks:
    """A simulated trial cut into chunks, alternately JSON and binary EXO1 bodies."""

    trial: Trial
    edges: list[tuple[int, int]]

    @classmethod
    def of(cls, n_chunks: int) -> Chunks:
        """The simulated trial in ``n_chunks`` chunks."""
        trial = simulated()
        return cls(trial, bounds(len(trial), n_chunks))

    def body(self, index: int) -> tuple[bytes, str, int]:
        """Chunk ``index``: its body, content type and number of samples."""
        start, stop = self.edges[index % len(self.edges)]
        t0_shift = (index // len(self.edges)) * float(self.trial.time_s[-1] + 0.01)
        trial = self.trial
        if index % 2:
            body = binary_chunk(
                float(trial.time_s[start]) + t0_shift,
                trial.sample_rate_hz,
                trial.thigh_angle_deg[start:stop],
                trial.grf[start:stop],
            )
            return body, BINARY_TYPE, stop - start
        chunk = json_chunk(trial, start, stop)
        chunk["t0"] += t0_shift
        return json.dumps(chunk).encode(), "application/json", stop - start

    def angles(self, count: int) -> np.ndarray:
        """The thigh angles (float32) of the first ``count`` chunks, in order."""
        parts = [
            self.trial.thigh_angle_deg[slice(*self.edges[i % len(self.edges)])]
            for i in range(count)
        ]
        return np.concatenate(parts).astype(np.float32)


@dataclass
class DeviceUpload:
    """A device's spool and uploader (the real ones) sending to ``base_url``."""

    spool: Spool
    uploader: Uploader
    http: httpx.Client
    trial_id: int
    statuses: list[int | None] = field(default_factory=list)

    @classmethod
    def open(cls, path: Path, base_url: str, device: Provisioned) -> DeviceUpload:
        """A spool at ``path`` and an uploader whose waits are capped at 50 ms (tests only)."""
        spool = Spool(path)
        http = httpx.Client(base_url=base_url, headers=device.auth, timeout=30)
        statuses: list[int | None] = []
        uploader = Uploader(
            http,
            spool,
            sleep=lambda s: time.sleep(min(s, 0.05)),
            on_attempt=lambda a: statuses.append(a.status),
        )
        return cls(spool, uploader, http, device.trial_id, statuses)

    def spool_chunk(self, chunks: Chunks, index: int) -> int:
        """Spool chunk ``index`` (before any send, as the device does); returns its seq."""
        body, content_type, n = chunks.body(index)
        return int(self.spool.append(self.trial_id, body, content_type=content_type, n_samples=n))

    def drain(self, timeout_s: float) -> None:
        """Send until the spool is empty (fail after ``timeout_s``); nothing may be refused."""
        deadline = time.monotonic() + timeout_s
        while self.spool.pending_count():
            assert time.monotonic() < deadline, (self.uploader.stats, self.statuses[-10:])
            attempt = self.uploader.run_once()
            assert attempt is None or attempt.outcome is not Outcome.DEAD, attempt
        assert self.spool.dead_letter_count() == 0

    def close(self) -> None:
        """Close the client and the spool."""
        self.http.close()
        self.spool.close()


def assert_stored_once(clinic: Clinic, trial_id: int, chunks: Chunks, count: int) -> None:
    """Every one of ``count`` chunks stored once: counts, no gaps, the very samples sent."""
    meta = clinic.trial(trial_id)
    expected = chunks.angles(count)
    assert (meta["chunk_count"], meta["sample_count"], meta["missing_seqs"]) == (
        count,
        len(expected),
        [],
    ), meta
    stored = np.asarray(clinic.samples(trial_id)["thigh_angle_deg"], dtype=np.float32)
    assert np.array_equal(stored, expected)


# ----- a proxy that loses answers ------------------------------------------------------


async def _read_message(reader: asyncio.StreamReader) -> bytes:
    """One HTTP/1.1 message (head and body: Content-Length or chunked) as bytes."""
    head = await reader.readuntil(b"\r\n\r\n")
    length, chunked = 0, False
    for line in head.split(b"\r\n")[1:]:
        name, _, value = line.partition(b":")
        name = name.strip().lower()
        if name == b"content-length":
            length = int(value)
        elif name == b"transfer-encoding" and b"chunked" in value.lower():
            chunked = True
    if not chunked:
        return head + await reader.readexactly(length)
    body = b""
    while True:
        size_line = await reader.readuntil(b"\r\n")
        size = int(size_line.split(b";")[0], 16)
        body += size_line + await reader.readexactly(size + 2)
        if size == 0:
            return head + body


@dataclass
class Dropped:
    """A request whose answer the proxy swallowed, with the status the server gave it."""

    method: str
    path: str
    status: int


class LossyProxy:
    """HTTP/1.1 on a free loopback port, forwarded to ``upstream_port``.

    ``drop(method, path, n)`` is asked after the server answered the ``n``-th request
    (from 1) and its answer was read in full; True closes the client's connection instead
    of passing the answer on, so the client sees a transport error although the server
    did the work: a lost acknowledgement.
    """

    def __init__(self, upstream_port: int, drop: Callable[[str, str, int], bool]) -> None:
        self.upstream_port = upstream_port
        self.drop = drop
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.forwarded = 0
        self.dropped: list[Dropped] = []
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._server: asyncio.Server | None = None
        self._lock = threading.Lock()
        self._open: set[asyncio.StreamWriter] = set()  # used on the proxy's loop only

    def __enter__(self) -> LossyProxy:
        self._thread.start()
        start = asyncio.start_server(self._handle, "127.0.0.1", self.port)
        self._server = asyncio.run_coroutine_threadsafe(start, self._loop).result(30)
        return self

    def __exit__(self, *exc: object) -> None:
        asyncio.run_coroutine_threadsafe(self._shutdown(), self._loop).result(30)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(30)
        self._loop.close()

    async def _shutdown(self) -> None:
        assert self._server is not None
        self._server.close()
        for writer in list(self._open):  # the handlers see EOF and end by themselves
            writer.close()
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        if tasks:
            await asyncio.wait(tasks, timeout=10)

    async def _handle(self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter) -> None:
        upstream_w: asyncio.StreamWriter | None = None
        self._open.add(client_w)
        try:
            upstream_r, upstream_w = await asyncio.open_connection("127.0.0.1", self.upstream_port)
            self._open.add(upstream_w)
            while True:
                request = await _read_message(client_r)
                method, path = (part.decode() for part in request.split(b" ", 2)[:2])
                upstream_w.write(request)
                await upstream_w.drain()
                response = await _read_message(upstream_r)
                status = int(response.split(b" ", 2)[1])
                with self._lock:
                    self.forwarded += 1
                    lose = self.drop(method, path, self.forwarded)
                    if lose:
                        self.dropped.append(Dropped(method, path, status))
                if lose:
                    return  # the answer is gone: the client's connection closes unanswered
                client_w.write(response)
                await client_w.drain()
        except (asyncio.IncompleteReadError, ConnectionError, asyncio.LimitOverrunError):
            return  # either side closed: close the other
        finally:
            for writer in (client_w, upstream_w):
                if writer is not None:
                    writer.close()
                    self._open.discard(writer)


# ----- private PostgreSQL and Mosquitto ------------------------------------------------


def _postgres_bin() -> Path | None:
    found = sorted(Path("/usr/lib/postgresql").glob("*/bin/pg_ctl"))
    return found[-1].parent if found else None


class PrivatePostgres:
    """A PostgreSQL cluster of its own (initdb as ``postgres``) on a free loopback port."""

    def __init__(self) -> None:
        self.port = _free_port()
        self.root = Path(tempfile.mkdtemp(prefix="exotune-faults-pg-"))
        self.data = self.root / "data"
        self.bin = _postgres_bin()
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def problem(self) -> str | None:
        """Why a private cluster cannot run here, or None."""
        if self.bin is None:
            return "no PostgreSQL binaries under /usr/lib/postgresql"
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return "no 'postgres' user to run initdb as"
        if shutil.which("runuser") is None:
            return "no runuser"
        return None

    def _as_postgres(self, *args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["runuser", "-u", "postgres", "--", *args],
            capture_output=True,
            text=True,
            timeout=180,
        )

    def init(self) -> str | None:
        """initdb into the private directory; returns a problem or None."""
        assert self.bin is not None
        account = pwd.getpwnam("postgres")
        os.chown(self.root, account.pw_uid, account.pw_gid)
        made = self._as_postgres(
            str(self.bin / "initdb"), "-D", str(self.data), "-U", "postgres", "-A", "trust",
            "--no-sync",
        )  # fmt: skip
        return None if made.returncode == 0 else f"initdb failed: {made.stderr.strip()}"

    def start(self) -> None:
        """pg_ctl start (waits until it accepts connections)."""
        assert self.bin is not None
        options = (
            f"-p {self.port} -c listen_addresses=127.0.0.1 -k {self.root} "
            "-c fsync=off -c max_connections=60"
        )
        started = self._as_postgres(
            str(self.bin / "pg_ctl"), "-D", str(self.data), "-l", str(self.root / "log"),
            "-o", options, "-w", "-t", "120", "start",
        )  # fmt: skip
        assert started.returncode == 0, started.stdout + started.stderr

    def stop(self) -> None:
        """pg_ctl stop -m fast: connections are ended, as in a restart for maintenance."""
        assert self.bin is not None
        self._as_postgres(
            str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", "fast", "-w", "-t", "120", "stop"
        )

    def remove(self) -> None:
        """Stop (if running) and delete the cluster."""
        if self.bin is not None and (self.data / "postmaster.pid").exists():
            self.stop()
        shutil.rmtree(self.root, ignore_errors=True)


def port_open(port: int) -> bool:
    """True when something accepts TCP connections on loopback ``port``."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1):
            return True
    except OSError:
        return False


class PrivateMosquitto:
    """A Mosquitto broker of its own on a free loopback port, to be stopped and restarted."""

    def __init__(self, root: Path) -> None:
        self.port = _free_port()
        self.url = f"mqtt://127.0.0.1:{self.port}"
        self.root = root
        self.config = root / "mosquitto.conf"
        self.process: subprocess.Popen[bytes] | None = None
        self.binary = shutil.which("mosquitto") or (
            "/usr/sbin/mosquitto" if Path("/usr/sbin/mosquitto").exists() else None
        )

    def start(self) -> None:
        """Start the broker and wait until it accepts connections."""
        assert self.binary is not None
        self.root.mkdir(parents=True, exist_ok=True)
        self.config.write_text(
            f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
        )
        with (self.root / "mosquitto.log").open("ab") as out:
            self.process = subprocess.Popen(
                [self.binary, "-c", str(self.config)], stdout=out, stderr=subprocess.STDOUT
            )
        wait_for(lambda: port_open(self.port), 30, f"mosquitto on port {self.port}")

    def stop(self) -> None:
        """Stop the broker (SIGTERM) and wait until the port is closed."""
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(timeout=30)
        wait_for(lambda: not port_open(self.port), 30, "mosquitto to stop")


# ----- figures -------------------------------------------------------------------------

FIGURES_FILE = os.environ.get("EXOTUNE_RELIABILITY_FIGURES")


def record_figures(suite: str, **figures: object) -> None:
    """Append a suite's counts (requests, faults, losses) as a JSON line to the file named by
    ``EXOTUNE_RELIABILITY_FIGURES``, if set: the figures of docs/reliability.md."""
    if not FIGURES_FILE:
        return
    with open(FIGURES_FILE, "a", encoding="utf-8") as out:
        out.write(json.dumps({"suite": suite, **figures}, sort_keys=True) + "\n")
