"""Shared pieces of the device tests: signed documents, simulated trials, a real server."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import threading
import time
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import httpx
import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from api.test_live_server import EXOTUNE, PASSWORD, _cli, _env, _free_port
from exotune.core.events import detect_events
from exotune.core.sim import SimulatedTrial, draw_subject, simulate_trial
from exotune.core.types import ThresholdSet
from exotune.device import document
from exotune.device.sources import Sample
from exotune.device.state import load_public_key
from exotune.server.settings import Settings

API = "/api/v1"
SERIAL = "EW-TEST-1"
ISSUED_AT = "2026-12-14T19:45:12.123456Z"


def make_document(
    key: Ed25519PrivateKey,
    *,
    thresholds: ThresholdSet | None = None,
    version: int = 1,
    serial: str = SERIAL,
    exo_model: str = "ewalk",
    subject_code: str = "SIM-001",
    issued_at: str = ISSUED_AT,
    subject_id: int | None = None,
    **fields: Any,
) -> dict[str, Any]:
    """A signed threshold document as the server makes them (docs/device-channel.md §1);
    without ``subject_id`` as a server before issue 17's review made them."""
    body = (thresholds or ThresholdSet.default(exo_model)).to_dict()
    body.pop("exo_model")
    doc = {
        "format": document.FORMAT,
        "subject_code": subject_code,
        "device_serial": serial,
        "exo_model": exo_model,
        "version": version,
        "threshold_set_id": 10 + version,
        **body,
        "approved_by": "clinician@clinic.test",
        "approved_at": issued_at,
        "meaning": "approved for use",
        "issued_at": issued_at,
        "key_id": "",
    } | fields
    if subject_id is not None:
        doc[document.SUBJECT_ID] = subject_id
    return document.sign(doc, key)


@cache
def simulated(exo: str = "ewalk", seed: int = 3) -> SimulatedTrial:
    """One typical protocol trial (all six transitions) at 100 Hz."""
    subject = draw_subject(
        np.random.default_rng(seed), code=f"SIM-{seed:03d}", exo_model=exo, profile="typical"
    )
    return simulate_trial(subject, np.random.default_rng(seed + 7), sample_rate_hz=100.0)


def grf_reference(sim: SimulatedTrial) -> float:
    """The GRF reference the offline detectors use for this trial (the device's calibration)."""
    base = ThresholdSet.default(sim.trial.exo_model)
    return detect_events(sim.trial, base.thr_band_deg, base.detector).grf_reference


def samples_of(sim: SimulatedTrial, start_s: float) -> list[Sample]:
    """The trial's samples stamped with device-clock times from ``start_s``."""
    t = sim.trial
    return [
        Sample(start_s + float(ts), float(a), float(g))
        for ts, a, g in zip(t.time_s, t.thigh_angle_deg, t.grf, strict=True)
    ]


# ----- a real server -------------------------------------------------------------------


#: How long ``ServerProcess.start`` waits for ``/readyz`` before it gives up.
START_TIMEOUT_S = 120.0


class ServerProcess:
    """``exotune serve`` on one data directory and port; it can be killed and started again."""

    def __init__(self, data_dir: Path, **settings: str) -> None:
        self.env = _env(Settings(data_dir=data_dir), _free_port()) | settings
        self.url = f"http://127.0.0.1:{self.env['EXOTUNE_PORT']}"
        self.log = data_dir.parent / f"serve-{self.env['EXOTUNE_PORT']}.log"
        self.process: subprocess.Popen[str] | None = None

    def start(self) -> None:
        """Start it and wait until ``/readyz`` answers."""
        with self.log.open("a") as out:
            self.process = subprocess.Popen(
                [EXOTUNE, "serve"], env=self.env, stdout=out, stderr=subprocess.STDOUT, text=True
            )
        # A start-up wait, not a speed check: a loaded CI machine may need far more than 30 s.
        deadline = time.monotonic() + START_TIMEOUT_S
        with httpx.Client(base_url=self.url, timeout=5) as client:
            while time.monotonic() < deadline:
                if self.process.poll() is not None:
                    raise AssertionError(f"exotune serve exited:\n{self.log.read_text()}")
                try:
                    if client.get("/readyz").status_code == 200:
                        return
                except httpx.TransportError:
                    pass
                time.sleep(0.05)
        self.stop()  # no server left running after a failed start
        raise AssertionError(f"exotune serve never became ready:\n{self.log.read_text()}")

    def kill(self) -> None:
        """SIGKILL: no shutdown, no flush, as a power cut would stop it."""
        assert self.process is not None
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=30)

    def freeze(self) -> None:
        """SIGSTOP: the server stops answering but keeps its connections, as on a network drop."""
        assert self.process is not None
        self.process.send_signal(signal.SIGSTOP)

    def thaw(self) -> None:
        """SIGCONT after ``freeze``."""
        assert self.process is not None
        self.process.send_signal(signal.SIGCONT)

    def stop(self) -> None:
        """SIGTERM and wait (a still-running process only)."""
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.process.kill()


@dataclass
class Clinic:
    """A server with an admin, and a way to provision devices with a session and a trial."""

    server: ServerProcess
    admin: dict[str, str]

    @property
    def url(self) -> str:
        return self.server.url

    def client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, timeout=30, headers=self.admin)

    def server_key(self) -> Ed25519PublicKey:
        """The server's public key, as a device is provisioned with it (``--server-key``)."""
        return served_server_key(self.url)

    def provision(self, serial: str, code: str, *, exo: str = "ewalk") -> Provisioned:
        """A device, a subject, a session of both, and a recording trial."""
        with self.client() as http:
            subject = ok(http.post(f"{API}/subjects", json={"code": code, "exo_model": exo}))
            device = ok(http.post(f"{API}/devices", json={"serial": serial, "exo_model": exo}))
            visit = ok(
                http.post(
                    f"{API}/sessions", json={"subject_id": subject["id"], "device_id": device["id"]}
                )
            )
            trial = ok(http.post(f"{API}/sessions/{visit['id']}/trials"))
        return Provisioned(serial, device["token"], subject["id"], visit["id"], trial["id"])


@dataclass
class Provisioned:
    serial: str
    token: str
    subject_id: int
    session_id: int
    trial_id: int


def served_server_key(url: str) -> Ed25519PublicKey:
    """The public key the server at ``url`` signs with (``GET /device/signing-key``)."""
    with httpx.Client(base_url=url, timeout=30) as http:
        return load_public_key(ok(http.get(f"{API}/device/signing-key"))["pem"].encode())


def ok(response: httpx.Response, status: int | tuple[int, ...] = (200, 201)) -> Any:
    """The JSON of a response with the expected status."""
    expected = (status,) if isinstance(status, int) else status
    assert response.status_code in expected, (response.request.url, response.text)
    return response.json()


def start_clinic(data_dir: Path, **settings: str) -> Clinic:
    """A fresh server with an admin account (made by ``exotune users create``)."""
    server = ServerProcess(data_dir, **settings)
    made = _cli(
        server.env, "users", "create", "--email", "admin@clinic.test", "--role", "admin",
        stdin=PASSWORD + "\n",
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    server.start()
    with httpx.Client(base_url=server.url, timeout=30) as http:
        token = ok(
            http.post(
                f"{API}/auth/token", data={"username": "admin@clinic.test", "password": PASSWORD}
            )
        )["access_token"]
    return Clinic(server, {"Authorization": f"Bearer {token}"})


def sigterm_once(args: list[str], *, marker: str) -> tuple[int, str]:
    """Run an ``exotune`` command until a line of its output holds ``marker``, then SIGTERM it;
    its exit code and all it printed (stdout and stderr in one stream)."""
    env = {k: v for k, v in os.environ.items() if k != "COLUMNS"}
    process = subprocess.Popen(
        [EXOTUNE, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
    )
    lines: queue.Queue[str] = queue.Queue()
    reader = threading.Thread(target=lambda: [lines.put(x) for x in process.stdout or ()])
    reader.start()
    seen: list[str] = []
    try:
        while not any(marker in line for line in seen):
            assert process.poll() is None, "".join(seen)
            seen.append(lines.get(timeout=60))
        process.send_signal(signal.SIGTERM)
        process.wait(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    reader.join(timeout=10)
    while not lines.empty():
        seen.append(lines.get())
    return process.returncode, "".join(seen)
