"""Load: devices streaming at 500 Hz, observers labelling and device long-polls, together.

A real ``exotune serve`` (one uvicorn process) on SQLite and on PostgreSQL. Through HTTP: an
admin makes the observers, one subject, device and session per simulated device, and a
recording trial in each. Then, for a fixed duration and all at once:

- every device streams its trial in real time: a chunk of 0.1 s (50 samples at 500 Hz, the
  binary EXO1 body) every 0.1 s on its own clock, each sent again after ``Retry-After`` while
  refused (429/503) or after a transport error, as the device client does;
- every device long-polls its twin (``GET /device/state?wait=…`` with ``If-None-Match``);
- every observer labels the trials given to it, one label every 0.5 s, and sends every fifth
  label twice (a browser retry: same ``client_id``).

Afterwards every trial is read back: each chunk stored exactly once (``chunk_count``,
``sample_count``, no missing seq) and each label exactly once (the set of ``client_id``s,
no duplicates). The figures (requests, throughput, p50/p99 latencies, refusals, errors) are
printed and, with ``EXOTUNE_RELIABILITY_REPORT=DIR``, written to ``DIR/load-<db>.json``.

Quick budget: 5 devices, 2 observers, 4 s. Full (``EXOTUNE_RELIABILITY=full``): 50 devices,
10 observers, 60 s — the issue's load. Latencies are reported, never asserted.
"""

from __future__ import annotations

import asyncio
import json
import os
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from api.test_live_server import (
    _cli,
    _env,
    _free_port,
    _ok,
    _token,
    create_admin,
    running_server,
)
from api.trialdata import binary_chunk
from exotune.server.settings import Settings

from .conftest import FULL, budget

# Its figures (throughput, p50/p99) are those of this load alone: never beside other tests.
pytestmark = pytest.mark.serial

API = "/api/v1"
PASSWORD = "correct horse battery"  # create_admin's
RATE_HZ = 500.0
CHUNK_S = 0.1
SAMPLES = round(RATE_HZ * CHUNK_S)
LABEL_EVERY_S = 0.5
MODES = ("walk", "sit", "walk", "stair_ascent", "walk", "stair_descent")
N_DEVICES = budget(5, 50)
N_OBSERVERS = budget(2, 10)
DURATION_S = float(budget(4, 60))
LONG_POLL_WAIT_S = budget(2, 20)
#: How long a device or browser keeps re-sending one request before it counts as lost.
PATIENCE_S = 180.0


@dataclass
class Tally:
    """What one kind of request saw."""

    latencies_s: list[float] = field(default_factory=list)
    statuses: dict[int, int] = field(default_factory=dict)
    refused: int = 0  # 429/503 answers, sent again
    resent_after_error: int = 0  # transport errors, sent again
    errors: list[str] = field(default_factory=list)

    def add(self, other: Tally) -> None:
        """Fold ``other`` into this one."""
        self.latencies_s += other.latencies_s
        for status, n in other.statuses.items():
            self.statuses[status] = self.statuses.get(status, 0) + n
        self.refused += other.refused
        self.resent_after_error += other.resent_after_error
        self.errors += other.errors

    def figures(self, seconds: float) -> dict[str, Any]:
        """Counts, rate and latency percentiles (ms) for the report."""
        answered = sum(self.statuses.values())
        p50, p99 = np.percentile(self.latencies_s, [50, 99]) * 1e3 if answered else (0, 0)
        return {
            "answered": answered,
            "per_s": round(answered / seconds, 1),
            "statuses": {str(k): v for k, v in sorted(self.statuses.items())},
            "p50_ms": round(float(p50), 1),
            "p99_ms": round(float(p99), 1),
            "max_ms": round(max(self.latencies_s, default=0.0) * 1e3, 1),
            "refused_then_resent": self.refused,
            "resent_after_transport_error": self.resent_after_error,
            "errors": len(self.errors),
        }


async def _send(
    client: httpx.AsyncClient,
    method: str,
    url: str,
    tally: Tally,
    ok: tuple[int, ...],
    **kwargs: Any,
) -> httpx.Response | None:
    """One request as a device or a browser makes it: again after refusals and lost answers.

    After a lost answer (a transport error, a client timeout on a loaded machine) the first
    attempt may have been stored: the re-send's answer is then the replay's 200, which the
    API documents for chunks and labels, and it counts as success.

    Like the device client's spool, a chunk is held until the server answers it, also past
    the end of the load (the last chunk in hand is finished, no new one is started): on a
    slow machine the server sheds load with 503s and the backlog drains once the load stops.
    Only a server that answers nothing for ``PATIENCE_S`` is an error (then the request
    counts as not sent).
    """
    deadline = time.monotonic() + PATIENCE_S
    while time.monotonic() < deadline:
        started = time.perf_counter()
        try:
            response = await client.request(method, url, **kwargs)
        except httpx.TransportError:
            tally.resent_after_error += 1
            if method in ("PUT", "POST"):
                ok = (*ok, 200)
            await asyncio.sleep(0.2)
            continue
        if response.status_code in (429, 503):
            tally.refused += 1
            await asyncio.sleep(float(response.headers.get("Retry-After", "1")))
            continue
        tally.latencies_s.append(time.perf_counter() - started)
        tally.statuses[response.status_code] = tally.statuses.get(response.status_code, 0) + 1
        if response.status_code not in ok:
            tally.errors.append(f"{method} {url}: {response.status_code} {response.text[:200]}")
        return response
    tally.errors.append(f"{method} {url}: not answered within {PATIENCE_S:g} s")
    return None


@dataclass(frozen=True)
class Device:
    """A simulated device: its token and the trial it streams."""

    token: str
    trial_id: int


async def _stream(base: str, device: Device, stop_at: float, tally: Tally) -> int:
    """Chunks every 0.1 s on the device's own clock until ``stop_at``; returns how many."""
    headers = {
        "Authorization": f"Bearer {device.token}",
        "Content-Type": "application/octet-stream",
    }
    t = np.arange(SAMPLES) / RATE_HZ
    seq, start = 0, time.monotonic()
    async with httpx.AsyncClient(base_url=base, timeout=30) as client:
        while time.monotonic() < stop_at:
            t0 = 1.765e9 + seq * CHUNK_S
            angle = 20.0 * np.sin(2 * np.pi * 0.9 * (t + seq * CHUNK_S)) + 0.01 * device.trial_id
            body = binary_chunk(t0, RATE_HZ, angle, np.ones(SAMPLES))
            url = f"{API}/device/trials/{device.trial_id}/chunks/{seq}"
            if (
                await _send(client, "PUT", url, tally, (201,), content=body, headers=headers)
                is None
            ):
                break  # never answered: the device still holds it (reported as an error)
            seq += 1
            await asyncio.sleep(max(0.0, start + seq * CHUNK_S - time.monotonic()))
    return seq


async def _long_poll(base: str, device: Device, stop_at: float, tally: Tally) -> None:
    """The device's twin loop: long-poll with the last ETag until ``stop_at``."""
    headers = {"Authorization": f"Bearer {device.token}"}
    etag: str | None = None
    async with httpx.AsyncClient(base_url=base, timeout=LONG_POLL_WAIT_S + 30) as client:
        while (wait := min(LONG_POLL_WAIT_S, stop_at - time.monotonic())) >= 0.5:
            conditional = headers | ({"If-None-Match": etag} if etag else {})
            response = await _send(
                client,
                "GET",
                f"{API}/device/state",
                tally,
                (200, 304),
                params={"wait": round(wait, 1)},
                headers=conditional,
            )
            if response is None:
                return
            etag = response.headers.get("ETag", etag)


async def _label(
    base: str, auth: dict[str, str], trial_ids: list[int], stop_at: float, tally: Tally
) -> dict[int, set[str]]:
    """One label every 0.5 s on the observer's trials in turn; every fifth sent twice."""
    posted: dict[int, set[str]] = {trial_id: set() for trial_id in trial_ids}
    k, start = 0, time.monotonic()
    async with httpx.AsyncClient(base_url=base, timeout=30, headers=auth) as client:
        while time.monotonic() < stop_at:
            trial_id = trial_ids[k % len(trial_ids)]
            body = {
                "t_s": 1.765e9 + k,
                "mode": MODES[k % len(MODES)],
                "client_id": uuid.uuid4().hex,
            }
            url = f"{API}/trials/{trial_id}/labels"
            if await _send(client, "POST", url, tally, (201,), json=body) is not None:
                posted[trial_id].add(body["client_id"])
            if k % 5 == 4:  # the browser's retry: the stored label comes back, nothing new
                await _send(client, "POST", url, tally, (200,), json=body)
            k += 1
            await asyncio.sleep(max(0.0, start + k * LABEL_EVERY_S - time.monotonic()))
    return posted


def _set_up(client: httpx.Client) -> tuple[list[Device], list[dict[str, str]], dict[str, str]]:
    """Observers, and per device a subject, the device, a session and a recording trial."""
    admin = _token(client, "admin@clinic.test")
    observers = []
    for k in range(N_OBSERVERS):
        email = f"observer-{k:02d}@clinic.example"
        body = {"email": email, "role": "observer", "password": PASSWORD}
        _ok(client.post(f"{API}/users", json=body, headers=admin))
        observers.append(_token(client, email))
    devices = []
    for k in range(N_DEVICES):
        subject = _ok(
            client.post(
                f"{API}/subjects",
                json={"code": f"S-LOAD-{k:03d}", "exo_model": "ewalk"},
                headers=admin,
            )
        )
        device = _ok(
            client.post(
                f"{API}/devices",
                json={"serial": f"EW-L{k:03d}", "exo_model": "ewalk"},
                headers=admin,
            )
        )
        visit = _ok(
            client.post(
                f"{API}/sessions",
                json={"subject_id": subject["id"], "device_id": device["id"]},
                headers=admin,
            )
        )
        trial = _ok(client.post(f"{API}/sessions/{visit['id']}/trials", headers=observers[0]))
        devices.append(Device(device["token"], trial["id"]))
    return devices, observers, admin


async def _run(
    base: str, devices: list[Device], observers: list[dict[str, str]]
) -> tuple[dict[str, Tally], list[int], dict[int, set[str]], float]:
    stop_at = time.monotonic() + DURATION_S
    tallies = {"chunks": Tally(), "labels": Tally(), "long_polls": Tally()}
    parts = {name: [Tally() for _ in devices] for name in ("chunks", "long_polls")}
    label_parts = [Tally() for _ in observers]
    trial_ids = [d.trial_id for d in devices]
    started = time.monotonic()
    results = await asyncio.gather(
        *(_stream(base, d, stop_at, parts["chunks"][i]) for i, d in enumerate(devices)),
        *(_long_poll(base, d, stop_at, parts["long_polls"][i]) for i, d in enumerate(devices)),
        *(
            _label(base, auth, trial_ids[i :: len(observers)], stop_at, label_parts[i])
            for i, auth in enumerate(observers)
        ),
    )
    seconds = time.monotonic() - started
    for name, tallies_of in (*parts.items(), ("labels", label_parts)):
        for tally in tallies_of:
            tallies[name].add(tally)
    sent = [int(n) for n in results[: len(devices)]]
    posted: dict[int, set[str]] = {}
    for part in results[2 * len(devices) :]:
        assert isinstance(part, dict)
        posted |= part
    return tallies, sent, posted, seconds


def test_devices_observers_and_long_polls_under_load_lose_and_double_nothing(
    settings: Settings,
) -> None:
    env = _env(settings, _free_port())
    if settings.database_url:
        upgraded = _cli(env, "db", "upgrade")
        assert upgraded.returncode == 0, upgraded.stderr
    create_admin(env)
    with running_server(env) as (client, _output):
        devices, observers, admin = _set_up(client)
        tallies, sent, posted, seconds = asyncio.run(_run(str(client.base_url), devices, observers))
        problems = []
        stored_samples = stored_labels = 0
        for device, n_chunks in zip(devices, sent, strict=True):
            _ok(client.post(f"{API}/trials/{device.trial_id}/stop", headers=admin), 200)
            meta = _ok(client.get(f"{API}/trials/{device.trial_id}", headers=admin), 200)
            got = (meta["chunk_count"], meta["sample_count"], meta["missing_seqs"])
            if got != (n_chunks, n_chunks * SAMPLES, []):
                problems.append(f"trial {device.trial_id}: {got}, sent {n_chunks} chunks")
            stored_samples += meta["sample_count"]
            labels = _ok(client.get(f"{API}/trials/{device.trial_id}/labels", headers=admin), 200)
            ids = [label["client_id"] for label in labels]
            if len(ids) != len(set(ids)) or set(ids) != posted[device.trial_id]:
                problems.append(f"trial {device.trial_id}: labels {len(ids)} stored")
            stored_labels += len(ids)

    report = {
        "database": settings.effective_database_url.split(":", 1)[0],
        "full": FULL,
        "devices": N_DEVICES,
        "observers": N_OBSERVERS,
        "seconds": round(seconds, 1),
        "offered_samples_per_s": N_DEVICES * RATE_HZ,
        "stored_samples": stored_samples,
        "stored_samples_per_s": round(stored_samples / seconds),
        "stored_labels": stored_labels,
        "lost_or_doubled": len(problems),
        **{name: tally.figures(seconds) for name, tally in tallies.items()},
    }
    print("\nload report:", json.dumps(report, indent=1))  # noqa: T201  (the suite's figures)
    if (out := os.environ.get("EXOTUNE_RELIABILITY_REPORT")) is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        (Path(out) / f"load-{report['database']}.json").write_text(json.dumps(report, indent=1))
    assert problems == []
    for name, tally in tallies.items():
        assert tally.errors == [], (name, tally.errors[:5])
    assert sum(sent) > 0
    assert stored_labels > 0
    assert tallies["long_polls"].statuses  # the twins were polled all along
