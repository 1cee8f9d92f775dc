"""400 logged-in requests at once are all answered (issue 17 #4: the pool stall).

Before: 200 concurrent observer ``GET /subjects?limit=1`` against ``exotune serve`` got 0
answers in 90 s (80 × 503 "QueuePool limit", 120 timeouts), because each request held its
pooled connection while it waited for a thread. Now (``exotune.server.admission``) a caller
has at most ``api_max_inflight_per_caller`` requests in hand (more: 429) and the process at most
pool size + overflow − 2 (more wait, then 503), so every request gets an answer.

A real ``exotune serve`` on SQLite and PostgreSQL; at once: 26 observers and 10 clinicians
reading and writing (every kind of page the dashboard loads, new subjects), one observer
sending 40 at once, and one device polling its twin 20 times at once. Every request must be
answered within ``ANSWER_S`` with 2xx, or 429/503 carrying ``Retry-After``; every subject
answered 201 is stored once and none refused is stored. The counts are printed.
"""

from __future__ import annotations

import asyncio
import socket
import time
import uuid
from collections import Counter
from dataclasses import dataclass
from typing import Any

import httpx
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
from exotune.server.settings import Settings

API = "/api/v1"
PASSWORD = "correct horse battery"  # create_admin's
ANSWER_S = 60.0  # no request may wait longer for its answer (the stall: none in 90 s)
N_OBSERVERS, N_CLINICIANS = 26, 10
FLOOD = 40  # one observer's requests at once
DEVICE_POLLS = 20


@dataclass(frozen=True)
class Call:
    who: str  # observer, clinician, flood, device
    method: str
    url: str
    headers: dict[str, str]
    json: dict[str, Any] | None = None


@dataclass(frozen=True)
class Answer:
    call: Call
    status: int | str  # the status, or the transport error's name
    retry_after: str | None
    seconds: float


def _set_up(client: httpx.Client) -> tuple[list[Call], str]:
    """Users, a subject and a device through the API; the 400 calls; the new codes' prefix."""
    admin = _token(client, "admin@clinic.test", PASSWORD)
    tokens: dict[str, list[dict[str, str]]] = {"observer": [], "clinician": []}
    for role, n in (("observer", N_OBSERVERS + 1), ("clinician", N_CLINICIANS)):
        for i in range(n):
            email = f"{role}{i}@clinic.test"
            body = {"email": email, "role": role, "password": PASSWORD}
            _ok(client.post(f"{API}/users", json=body, headers=admin))
            tokens[role].append(_token(client, email, PASSWORD))
    subject = _ok(client.post(f"{API}/subjects", json={"code": "CC-1", "exo_model": "ewalk"},
                              headers=tokens["clinician"][0]))  # fmt: skip
    device = _ok(
        client.post(
            f"{API}/devices", json={"serial": "CC-DEV", "exo_model": "ewalk"}, headers=admin
        )
    )
    device_auth = {"Authorization": f"Bearer {device['token']}"}
    sid = subject["id"]
    reads = [
        f"{API}/subjects?limit=1",
        f"{API}/subjects/{sid}",
        f"{API}/devices",
        f"{API}/sessions",
        f"{API}/auth/me",
        f"{API}/subjects/{sid}/threshold-sets",
        f"{API}/subjects/{sid}/trials",
        f"{API}/subjects/{sid}/tuning-jobs",
        f"{API}/subjects?q=CC",
        f"{API}/sessions?open=true",
    ]
    prefix = f"CC-{uuid.uuid4().hex[:6]}"
    calls = [
        Call("observer", "GET", url, headers) for headers in tokens["observer"][1:] for url in reads
    ]
    for k, headers in enumerate(tokens["clinician"]):
        calls += [Call("clinician", "GET", url, headers) for url in reads[:4]]
        calls += [
            Call("clinician", "POST", f"{API}/subjects", headers,
                 {"code": f"{prefix}-{k}-{j}", "exo_model": "ewalk"})
            for j in range(4)
        ]  # fmt: skip
    flood = tokens["observer"][0]
    calls += [Call("flood", "GET", f"{API}/subjects?limit=1", flood) for _ in range(FLOOD)]
    calls += [Call("device", "GET", f"{API}/device/state", device_auth)] * DEVICE_POLLS
    return calls, prefix


async def _burst(base_url: str, calls: list[Call]) -> list[Answer]:
    limits = httpx.Limits(max_connections=len(calls), max_keepalive_connections=len(calls))
    async with httpx.AsyncClient(base_url=base_url, timeout=ANSWER_S, limits=limits) as http:
        start = time.monotonic()

        async def one(call: Call) -> Answer:
            try:
                response = await http.request(
                    call.method, call.url, headers=call.headers, json=call.json
                )
            except httpx.HTTPError as exc:
                return Answer(call, type(exc).__name__, None, time.monotonic() - start)
            return Answer(
                call,
                response.status_code,
                response.headers.get("retry-after"),
                time.monotonic() - start,
            )

        return list(await asyncio.gather(*(one(call) for call in calls)))


def _served(settings: Settings) -> dict[str, str]:
    """The environment of a server on ``settings``, its schema upgraded and its admin made."""
    env = _env(settings, _free_port())
    if settings.database_url:
        upgraded = _cli(env, "db", "upgrade")
        assert upgraded.returncode == 0, upgraded.stderr
    create_admin(env)
    return env


def test_400_concurrent_logged_in_requests_are_all_answered(settings: Settings) -> None:
    with running_server(_served(settings)) as (client, _output):
        calls, prefix = _set_up(client)
        assert len(calls) == 400
        answers = asyncio.run(_burst(str(client.base_url), calls))
        admin = _token(client, "admin@clinic.test", PASSWORD)
        listed = _ok(client.get(f"{API}/subjects", params={"limit": 1000}, headers=admin), 200)
        ready = client.get("/readyz")
    by_kind = {
        who: Counter(a.status for a in answers if a.call.who == who)
        for who in ("observer", "clinician", "flood", "device")
    }
    slowest = max(a.seconds for a in answers)
    print(f"400 at once on {settings.database_url or 'sqlite'}: {by_kind}; "  # noqa: T201
          f"last answer after {slowest:.1f} s")  # fmt: skip
    unanswered = [a for a in answers if not isinstance(a.status, int)]
    assert unanswered == [], Counter(a.status for a in unanswered)
    assert {a.status for a in answers} <= {200, 201, 429, 503}, by_kind
    refused = [a for a in answers if a.status in (429, 503)]
    assert all(a.retry_after is not None and int(a.retry_after) >= 1 for a in refused)
    # One caller never has more than its share in hand: the flood is partly refused at once.
    assert by_kind["flood"][429] >= 1, by_kind["flood"]
    assert by_kind["flood"][200] >= 1, by_kind["flood"]
    # Writes: each subject answered 201 is stored, once; none refused is stored.
    created = {a.call.json["code"] for a in answers if a.call.json is not None and a.status == 201}
    stored = [s["code"] for s in listed if s["code"].startswith(prefix)]
    assert sorted(stored) == sorted(created)
    assert ready.status_code == 200
    # Most of the work is done, not refused: every observer and clinician got answers.
    assert by_kind["observer"][200] + by_kind["clinician"][200] + by_kind["clinician"][201] > 200


@pytest.mark.parametrize("n", [200])
def test_one_caller_sending_200_at_once_is_answered_at_once(settings: Settings, n: int) -> None:
    """The reproduction of the finding: one observer, 200 concurrent GET /subjects?limit=1."""
    with running_server(_served(settings)) as (client, _output):
        admin = _token(client, "admin@clinic.test", PASSWORD)
        calls = [Call("flood", "GET", f"{API}/subjects?limit=1", admin)] * n
        answers = asyncio.run(_burst(str(client.base_url), calls))
    statuses = Counter(a.status for a in answers)
    assert set(statuses) <= {200, 429}, statuses
    assert statuses[200] >= 1
    assert all(a.retry_after == "1" for a in answers if a.status == 429)


def test_event_streams_of_unknown_jobs_do_not_stall_the_process(settings: Settings) -> None:
    """Found in review: 200 concurrent GET /tuning-jobs/999999/events (one observer's token)
    held every connection while waiting for a thread, as the pool stall did: an ordinary
    request waited 119 s. The stream's database work takes a place like any request's."""
    with running_server(_served(settings)) as (client, _output):
        admin = _token(client, "admin@clinic.test", PASSWORD)
        calls = [Call("flood", "GET", f"{API}/tuning-jobs/999999/events", admin)] * 200
        probe_auth = _token(client, "admin@clinic.test", PASSWORD)  # another token: own share
        calls += [Call("probe", "GET", f"{API}/subjects?limit=1", probe_auth)]
        answers = asyncio.run(_burst(str(client.base_url), calls))
    statuses = Counter(a.status for a in answers if a.call.who == "flood")
    (probe,) = [a for a in answers if a.call.who == "probe"]
    assert set(statuses) <= {404, 503}, statuses  # every stream answered: no such job, or busy
    assert probe.status in (200, 503), probe


def test_bodies_sent_slowly_take_no_request_place(settings: Settings) -> None:
    """Found in review: 18 connections each sending half a body took all 18 places for good
    (the place was taken before the body was read), so every other request got 503."""
    with running_server(_served(settings)) as (client, _output):
        host, port = client.base_url.host, client.base_url.port
        assert port is not None
        slow = []
        for i in range(30):
            sock = socket.create_connection((host, port), timeout=30)
            head = (
                f"POST {API}/subjects HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer junk{i}\r\n"
                "Content-Type: application/json\r\nContent-Length: 1000\r\n\r\n{"
            )
            sock.sendall(head.encode())
            slow.append(sock)
        try:
            time.sleep(1.0)  # the server has read every head and waits for the bodies
            login = client.post(
                f"{API}/auth/token", data={"username": "admin@clinic.test", "password": PASSWORD}
            )
            assert login.status_code == 200, login.text
            auth = {"Authorization": f"Bearer {login.json()['access_token']}"}
            listed = client.get(f"{API}/subjects", headers=auth)
            assert listed.status_code == 200, listed.text
        finally:
            for sock in slow:
                sock.close()
