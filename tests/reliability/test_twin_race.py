"""Approvals racing polls: no device is served its old set once the approval was answered.

The twin keeps each device's answer in memory (push/twin_cache.py) and drops it when the
device is notified, after the approval's commit and before its answer is sent
(``db.engine.after_commit``). A real ``exotune serve`` (SQLite and PostgreSQL): four
subjects, each in a session on its own device; per device two clients poll without pause
and one long-polls, while the four approvals are made at once. Every poll sent after its
subject's approval was answered must show the new set; every long-poll must be woken with
it. Reads that straddle a commit are where a kept answer could go stale.
"""

from __future__ import annotations

import asyncio
import socket
import time
from dataclasses import dataclass, field
from typing import Any

import httpx

from api.test_live_server import PASSWORD, _ok, _token, running_server
from exotune.server.settings import Settings

from .test_concurrency import _served

API = "/api/v1"
N_DEVICES = 4
POLLERS_PER_DEVICE = 2


@dataclass
class Device:
    subject_id: int
    headers: dict[str, str]
    etag: str = ""
    polls: list[tuple[float, int | None]] = field(default_factory=list)  # (sent at, version)


def _set_up(client: httpx.Client) -> tuple[dict[str, str], list[Device]]:
    admin = _token(client, "admin@clinic.test", PASSWORD)
    user = {"email": "racer@clinic.test", "role": "clinician", "password": PASSWORD}
    _ok(client.post(f"{API}/users", json=user, headers=admin))
    clinician = _token(client, "racer@clinic.test", PASSWORD)
    devices = []
    for k in range(N_DEVICES):
        body = {"code": f"RACE-{k}", "exo_model": "ewalk"}
        subject = _ok(client.post(f"{API}/subjects", json=body, headers=clinician))
        body = {"serial": f"RACE-DEV-{k}", "exo_model": "ewalk"}
        device = _ok(client.post(f"{API}/devices", json=body, headers=admin))
        body = {"subject_id": subject["id"], "device_id": device["id"]}
        _ok(client.post(f"{API}/sessions", json=body, headers=clinician))
        devices.append(Device(subject["id"], {"Authorization": f"Bearer {device['token']}"}))
    return clinician, devices


def _version(state: dict[str, Any]) -> int | None:
    document = state["desired"]["threshold_set"]
    return None if document is None else int(document["version"])


async def _race(base_url: str, clinician: dict[str, str], devices: list[Device]) -> list[Any]:
    async with httpx.AsyncClient(base_url=base_url, timeout=60) as http:
        for device in devices:
            held = await http.get(f"{API}/device/state", headers=device.headers)
            device.etag = held.headers["ETag"]
            assert _version(held.json()) == 0  # the Table I defaults

        proposals = []
        for device in devices:
            made = await http.post(
                f"{API}/subjects/{device.subject_id}/threshold-sets",
                json={"thresholds": {"W-SD": 8.0}},
                headers=clinician,
            )
            assert made.status_code == 201, made.text
            proposals.append(made.json())
        stop = asyncio.Event()

        async def poll(device: Device) -> None:
            while not stop.is_set():
                sent = time.monotonic()
                got = await http.get(f"{API}/device/state", headers=device.headers)
                if got.status_code == 200:
                    device.polls.append((sent, _version(got.json())))

        async def long_poll(device: Device) -> httpx.Response:
            headers = device.headers | {"If-None-Match": device.etag}
            return await http.get(f"{API}/device/state", params={"wait": 30}, headers=headers)

        async def approve(device: Device, proposal: dict[str, Any]) -> float:
            listed = await http.get(
                f"{API}/subjects/{device.subject_id}/threshold-sets", headers=clinician
            )
            body = {
                "password": PASSWORD,
                "meaning": "approved for use",
                "approve_despite": list(proposal["metrics"].get("approve_despite") or []),
            }
            done = await http.post(
                f"{API}/threshold-sets/{proposal['id']}/approve",
                json=body,
                headers=clinician | {"If-Match": listed.headers["ETag"]},
            )
            assert done.status_code == 200, done.text
            return time.monotonic()

        pollers = [asyncio.create_task(poll(d)) for d in devices for _ in range(POLLERS_PER_DEVICE)]
        waiting = [asyncio.create_task(long_poll(d)) for d in devices]
        await asyncio.sleep(0.3)
        answered = await asyncio.gather(
            *(approve(d, p) for d, p in zip(devices, proposals, strict=True))
        )
        await asyncio.sleep(0.5)
        stop.set()
        await asyncio.gather(*pollers)
        woken = await asyncio.gather(*waiting)
        return [answered, woken]


def test_no_poll_after_an_approval_is_served_the_old_set(settings: Settings) -> None:
    with running_server(_served(settings)) as (client, _output):
        clinician, devices = _set_up(client)
        answered, woken = asyncio.run(_race(str(client.base_url), clinician, devices))
    for device, approved_at, long_polled in zip(devices, answered, woken, strict=True):
        after = [version for sent, version in device.polls if sent > approved_at]
        assert after, "no poll was sent after the approval"
        assert set(after) == {1}, f"{device.subject_id}: polls after the approval saw {after}"
        assert long_polled.status_code == 200
        assert _version(long_polled.json()) == 1
        before = [version for sent, version in device.polls if sent <= approved_at]
        assert set(before) <= {0, 1}


def test_a_long_poll_whose_device_went_away_frees_its_place_at_once(settings: Settings) -> None:
    # A device has two waiting requests at most (a third: 429). One that lost its connection
    # must not keep a place until its wait is over, or the device's next polls are refused.
    with running_server(_served(settings)) as (client, _output):
        _, devices = _set_up(client)
        device = devices[0]
        held = client.get(f"{API}/device/state", headers=device.headers).headers["ETag"]
        host, port = client.base_url.host, client.base_url.port
        assert port is not None
        request = (
            f"GET {API}/device/state?wait=30 HTTP/1.1\r\nHost: {host}\r\n"
            f"Authorization: {device.headers['Authorization']}\r\nIf-None-Match: {held}\r\n\r\n"
        ).encode()
        for _ in range(3):  # more than the two places, one after another
            with socket.create_connection((host, port), timeout=5) as conn:
                conn.sendall(request)
                time.sleep(0.3)  # it waits now
        started = time.monotonic()
        while True:
            answered = client.get(
                f"{API}/device/state",
                params={"wait": 0.5},
                headers=device.headers | {"If-None-Match": held},
            )
            if answered.status_code != 429 or time.monotonic() - started > 10:
                break
            time.sleep(0.05)
        assert answered.status_code == 304, answered.text
        assert time.monotonic() - started < 2  # not after the abandoned waits' 30 s
