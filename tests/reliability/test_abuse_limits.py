"""Abuse limits: every one answers with a readable 4xx (and ``Retry-After`` where waiting helps).

Login failures per email and per client, the body size on every route that takes a body,
the samples of one chunk (JSON and binary), a device's chunk rate, the waiting long-polls
of one device, and ``limit`` on every list the API serves (the lists are found in the
OpenAPI schema, so a new list without a maximum fails here).
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import AsyncIterator
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from sqlalchemy.orm import Session

from api.factories import PASSWORD, count_rows, make_device, make_subject, make_token, make_user
from api.helpers import API, Api, acknowledging, bearer, serving
from api.trialdata import binary_chunk
from exotune.server.db import models
from exotune.server.db.base import utcnow
from exotune.server.schemas.trials import MAX_CHUNK_SAMPLES
from exotune.server.services.threshold_sets import propose_manual
from exotune.server.settings import Settings

from ._authz_routes import CASES, route_template
from ._authz_support import World, build_world

pytestmark = pytest.mark.anyio

ONES = dict.fromkeys(
    ("seq", "set_id", "job_id", "user_id", "device_id", "run_id", "grant_id"), 1
)  # path parameters
LISTED = (
    models.SubjectRow,
    models.DeviceRow,
    models.TrialRow,
    models.SampleChunkRow,
    models.LabelRow,
)


def assert_readable(response: httpx.Response, status: int, *words: str) -> None:
    """The answer has this status and one sentence naming the limit."""
    assert response.status_code == status, response.text
    detail = response.json()["detail"]
    assert isinstance(detail, str)
    assert detail.endswith("."), detail
    for word in words:
        assert word in detail, detail


def _retry_after_s(response: httpx.Response) -> int:
    value = int(response.headers["retry-after"])
    assert value >= 1
    return value


# --- Logins ----------------------------------------------------------------------------------


async def test_failed_logins_lock_the_email_on_both_login_endpoints(settings: Settings) -> None:
    strict = settings.model_copy(update={"login_max_failures": 3})
    async with serving(strict) as api:
        with api.db() as s:
            email = make_user(s, role="admin").email
            other = make_user(s).email
        for attempt in range(3):
            wrong = (
                await api.client.post(
                    f"{API}/auth/token", data={"username": email, "password": "wrong password"}
                )
                if attempt % 2
                else await api.client.post(
                    f"{API}/auth/login", json={"email": email, "password": "wrong password"}
                )
            )
            assert wrong.status_code == 401
        # the right password no longer helps, on either endpoint, until the window has passed
        for right in (
            await api.client.post(
                f"{API}/auth/token", data={"username": email, "password": PASSWORD}
            ),
            await api.client.post(f"{API}/auth/login", json={"email": email, "password": PASSWORD}),
        ):
            assert_readable(right, 429, "Too many failed logins")
            assert _retry_after_s(right) <= strict.login_window_s
        api.client.cookies.clear()
        fine = await api.client.post(
            f"{API}/auth/login", json={"email": other, "password": PASSWORD}
        )
        assert fine.status_code == 200  # another account of the same client is not locked


async def test_failed_logins_lock_the_client_whatever_the_emails(settings: Settings) -> None:
    strict = settings.model_copy(update={"login_max_failures_per_client": 4})
    async with serving(strict) as api:
        with api.db() as s:
            email = make_user(s).email
        for n in range(4):
            wrong = await api.client.post(
                f"{API}/auth/login",
                json={"email": f"rel-nobody-{n}@clinic.example", "password": "wrong password"},
            )
            assert wrong.status_code == 401
        locked = await api.client.post(
            f"{API}/auth/login", json={"email": email, "password": PASSWORD}
        )
        assert_readable(locked, 429, "Too many failed logins")
        _retry_after_s(locked)


# --- Body size -------------------------------------------------------------------------------


def _body_routes(app: FastAPI) -> set[tuple[str, str]]:
    spec = app.openapi()
    return {
        (method.upper(), path)
        for path, operations in spec["paths"].items()
        for method, operation in operations.items()
        if "requestBody" in operation
    }


MULTIPART_HEAD = (
    b'--rel\r\nContent-Disposition: form-data; name="file"; filename="big.csv"\r\n'
    b"Content-Type: text/csv\r\n\r\n"
)


async def _stream(head: bytes, size: int) -> AsyncIterator[bytes]:
    """A well-begun body of ``size`` bytes sent without Content-Length."""
    yield head
    for _ in range(size // 256):
        yield b"x" * 256


async def test_every_body_route_refuses_a_body_over_the_limit(settings: Settings) -> None:
    small = settings.model_copy(update={"max_body_bytes": 1024})
    async with serving(small) as api:
        with api.db() as s:
            world = build_world(s)
            admin = bearer(make_token(s, make_user(s, role="admin")))
            before = count_rows(s, *LISTED, models.AuditEventRow)
        routes = _body_routes(api.app)
        # every unsafe route, body or not: the limit is the server's, before any route runs
        cases = [c for c in CASES if c.method in ("POST", "PUT", "PATCH", "DELETE")]
        assert routes <= {(c.method, route_template(c.path)) for c in cases}
        tried = 0
        for case in cases:
            who = bearer(world.device_a_token) if "/device/" in case.path else admin
            url = case.path.format(**(ONES | vars(world)))
            kind, head = {"Content-Type": "application/json"}, b'{"notes": "'
            if case.form is not None:
                kind, head = {"Content-Type": "application/x-www-form-urlencoded"}, b"username="
            elif case.files is not None:
                kind = {"Content-Type": "multipart/form-data; boundary=rel"}
                head = MULTIPART_HEAD
            declared = await api.client.request(
                case.method, url, content=b"x" * 2048, headers=who | kind
            )
            assert_readable(declared, 413, "too large")  # from Content-Length, before reading
            tried += 1
            if (case.method, route_template(case.path)) in routes:  # counted as it is read
                streamed = await api.client.request(
                    case.method, url, content=_stream(head, 4096), headers=who | kind
                )
                assert_readable(streamed, 413, "too large")
                tried += 1
        with api.db() as s:
            assert count_rows(s, *LISTED, models.AuditEventRow) == before
    print(f"body limit: {tried} oversized bodies on {len(cases)} routes, all 413")  # noqa: T201


# --- Chunks ----------------------------------------------------------------------------------


def _url(world: World, seq: int) -> str:
    return f"{API}/device/trials/{world.recording_trial_id}/chunks/{seq}"


async def test_a_chunk_holds_at_most_the_sample_limit(api: Api) -> None:
    with api.db() as s:
        world = build_world(s)
        before = count_rows(s, models.SampleChunkRow)["sample_chunks"]
    device = bearer(world.device_a_token)
    octet = device | {"Content-Type": "application/octet-stream"}
    n = MAX_CHUNK_SAMPLES
    at_limit = binary_chunk(1.0, 100.0, [1.0] * n, [0.5] * n)
    assert (
        await api.client.put(_url(world, 0), content=at_limit, headers=octet)
    ).status_code == 201
    over = binary_chunk(1.0, 100.0, [1.0] * (n + 1), [0.5] * (n + 1))
    assert_readable(await api.client.put(_url(world, 1), content=over, headers=octet), 422, str(n))
    as_json: dict[str, Any] = {
        "t0": 1.0,
        "sample_rate_hz": 100,
        "thigh_angle_deg": [1.0] * (n + 1),
        "grf": [0.5] * (n + 1),
    }
    assert_readable(await api.client.put(_url(world, 2), json=as_json, headers=device), 422)
    with api.db() as s:
        assert count_rows(s, models.SampleChunkRow)["sample_chunks"] == before + 1


async def test_a_device_over_its_chunk_rate_gets_429_and_others_do_not(settings: Settings) -> None:
    # a bucket of one chunk refilled every 1000 s: the second upload is over the rate however
    # slowly this machine runs, and the first one of another device is not
    slow = settings.model_copy(update={"ingest_max_chunks_per_s_per_device": 0.001})
    async with serving(slow) as api:
        with api.db() as s:
            world = build_world(s)
            _other, other_token = make_device(s)
            before = count_rows(s, models.SampleChunkRow)["sample_chunks"]
        chunk = {"t0": 1.0, "sample_rate_hz": 100, "thigh_angle_deg": [1.0], "grf": [0.0]}
        device = bearer(world.device_a_token)
        assert (await api.client.put(_url(world, 0), json=chunk, headers=device)).status_code == 201
        over = await api.client.put(_url(world, 1), json=chunk, headers=device)
        assert_readable(over, 429, "faster than", "nothing was stored")
        assert _retry_after_s(over) > 100
        other = await api.client.get(f"{API}/device/state", headers=bearer(other_token))
        assert other.status_code == 200
        with api.db() as s:
            assert count_rows(s, models.SampleChunkRow)["sample_chunks"] == before + 1


# --- Long-polls ------------------------------------------------------------------------------


async def _until(condition: Any, *, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "timed out waiting"
        await asyncio.sleep(0.02)


async def test_at_most_two_long_polls_wait_per_device(api: Api) -> None:
    with api.db() as s:
        world = build_world(s)
        _other, other_token = make_device(s)
        admin = bearer(make_token(s, make_user(s, role="admin")))
    hub = api.app.state.twin_hub
    device = bearer(world.device_a_token)
    etag = (await api.client.get(f"{API}/device/state", headers=device)).headers["etag"]
    held = device | {"If-None-Match": etag}

    def poll(headers: dict[str, str], wait: float) -> asyncio.Task[httpx.Response]:
        return asyncio.create_task(
            api.client.get(f"{API}/device/state", params={"wait": wait}, headers=headers)
        )

    waiting = [poll(held, 30), poll(held, 30)]
    await _until(lambda: len(hub._deadlines[world.device_a_id]) == 2)
    third = await api.client.get(f"{API}/device/state", params={"wait": 30}, headers=held)
    assert_readable(third, 429)
    assert 1 <= _retry_after_s(third) <= 31
    # another device has slots of its own
    other = bearer(other_token)
    other_etag = (await api.client.get(f"{API}/device/state", headers=other)).headers["etag"]
    short = await api.client.get(
        f"{API}/device/state", params={"wait": 0.2}, headers=other | {"If-None-Match": other_etag}
    )
    assert short.status_code == 304
    # an approval ends both waits with the new state, and the slots are free again
    proposed = await api.client.post(
        f"{API}/subjects/{world.subject_id}/threshold-sets",
        json={"thresholds": {"W-S": 21.5}},
        headers=admin,
    )
    approved = await api.client.post(
        f"{API}/threshold-sets/{proposed.json()['id']}/approve",
        json={"password": PASSWORD, "meaning": "approved for use"} | acknowledging(proposed.json()),
        headers=admin | {"If-Match": proposed.headers["etag"]},
    )
    assert approved.status_code == 200
    answers = await asyncio.wait_for(asyncio.gather(*waiting), timeout=30)
    assert [a.status_code for a in answers] == [200, 200]
    new_etag = answers[0].headers["etag"]
    again = await api.client.get(
        f"{API}/device/state", params={"wait": 0.2}, headers=device | {"If-None-Match": new_etag}
    )
    assert again.status_code == 304


# --- Lists -----------------------------------------------------------------------------------


def list_operations(app: FastAPI) -> dict[str, dict[str, Any]]:
    """Every GET whose answer is a JSON array, with its query parameters."""
    found = {}
    for path, operations in app.openapi()["paths"].items():
        operation = operations.get("get")
        if operation is None:
            continue
        content = operation["responses"].get("200", {}).get("content", {})
        if content.get("application/json", {}).get("schema", {}).get("type") == "array":
            found[path] = {
                p["name"]: p["schema"]
                for p in operation.get("parameters", [])
                if p["in"] == "query"
            }
    return found


def test_every_list_has_a_bounded_limit_and_an_offset(tmp_path: Any) -> None:
    from exotune.server.app import create_app

    lists = list_operations(create_app(Settings(data_dir=tmp_path), migrate=False))
    assert len(lists) >= 10
    unbounded = {
        path: params.get("limit")
        for path, params in lists.items()
        if not (
            params.get("limit", {}).get("maximum", 10**9) <= 1000
            and params["limit"].get("minimum") == 1
            and params.get("offset", {}).get("minimum") == 0
        )
    }
    assert unbounded == {}, "lists without limit (1..≤1000) and offset (≥0)"


def _two_runs_and_grants(s: Session, world: World) -> None:
    """Two ended personalization runs and two ended exploration grants of the world's session."""
    owner = make_user(s, role="clinician")
    for _ in range(2):
        s.add(
            models.PersonalizationRunRow(
                session_id=world.session_id,
                subject_id=world.subject_id,
                method="bo",
                pairs=["W-S/S-W"],
                budget_per_pair=30,
                step_iterations=10,
                quiet_s=20.0,
                status="ended",
                end_reason="stopped",
                created_by=owner.id,
            )
        )
        proposed = propose_manual(
            s, subject_id=world.subject_id, document={"thresholds": {"W-S": 21.0}}, user=owner
        )
        s.add(
            models.ExplorationGrantRow(
                threshold_set_id=proposed.id,
                session_id=world.session_id,
                status="revoked",
                max_duration_s=300,
                granted_by=owner.id,
                bind_before=utcnow(),
            )
        )
    s.flush()


async def test_every_list_pages_and_refuses_limits_out_of_range(api: Api) -> None:
    with api.db() as s:
        world = build_world(s)
        admin = bearer(make_token(s, make_user(s, role="admin")))
        make_device(s)  # second ones of everything: every list has two entries or more
        second = make_subject(s, code="S-REL-02")
        s.add(models.VisitSessionRow(subject_id=second.id, created_by=make_user(s).id))
        s.add(models.TuningJobRow(subject_id=world.subject_id, method="sba", pair="S-W"))
        _two_runs_and_grants(s, world)
    label = f"{API}/labels/{world.label_id}"
    # a label with an edit, a second subject trial and threshold set, a second job: ≥ 2 each
    assert (await api.client.patch(label, json={"t_s": 1.5}, headers=admin)).status_code == 200
    for pair in ("W-S", "S-W"):
        sets = f"{API}/subjects/{world.subject_id}/threshold-sets"
        body = {"thresholds": {pair: 1.0}}
        assert (await api.client.post(sets, json=body, headers=admin)).status_code == 201
    await api.client.post(f"{API}/sessions/{world.session_id}/trials", headers=admin)
    ids = vars(world) | {"job_id": world.done_job_id}
    tried = 0
    for path, params in list_operations(api.app).items():
        url = path.format(**ids)
        whole = await api.client.get(url, headers=admin)
        assert whole.status_code == 200, (path, whole.text)
        everything = whole.json()
        assert len(everything) >= 2, (path, everything)
        first = await api.client.get(url, params={"limit": 1}, headers=admin)
        second = await api.client.get(url, params={"limit": 1, "offset": 1}, headers=admin)
        assert first.json() == everything[:1], path
        assert second.json() == everything[1:2], path
        top = params["limit"]["maximum"]
        for bad in ({"limit": top + 1}, {"limit": 0}, {"offset": -1}):
            assert_readable(
                await api.client.get(url, params=bad, headers=admin), 422, "Invalid request"
            )
            tried += 1
    print(f"lists: {tried} out-of-range limits refused")  # noqa: T201
