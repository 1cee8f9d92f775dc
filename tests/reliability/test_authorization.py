"""Authorization matrix: every route of the app × every kind of caller, through HTTP.

The one matrix of the project (the API tests' matrix was merged into it). The table names,
for each route the app serves, who may call it (a ``Rule`` from docs/api.md; the policies
are ``exotune.server.authz``) and the status of a successful call; the status every caller
must get follows from the rule (``expected_status``). The callers are the three roles, the
device of the trial's session (A) and another device (B), clinician browser sessions with
the right, no or another session's CSRF token, and ten dead credentials (none, expired,
logged out, deactivated, a cookie presented as a bearer token and vice versa, a rotated
device token, an unknown token). Cells that change state get fresh objects of their own,
so the order of cells does not matter; ``SEQUENCES`` are the few routes also called in
turn on one object, which shows that authorization is decided before the object's state.
A route missing from the table (served, or documented in the OpenAPI schema) fails the
coverage test. Every refusal is one readable sentence (``{"detail": "…."}``).
"""

from __future__ import annotations

import asyncio
import dataclasses
import itertools
import time
from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest
from fastapi import FastAPI
from fastapi.routing import APIRoute, APIWebSocketRoute
from httpx import Response
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from api.factories import PASSWORD, count_rows, make_device, make_subject, make_token, make_user
from api.helpers import API, Api, acknowledging, bearer, serving
from api.trialdata import binary_chunk, trial_csv
from exotune.device.frames import encode_frame
from exotune.server.app import create_app
from exotune.server.db import models
from exotune.server.db.engine import transaction
from exotune.server.db.models import VisitSessionRow
from exotune.server.services.jobs import FINISHED
from exotune.server.services.sessions import new_trial
from exotune.server.settings import Settings

from ._authz_routes import (
    CASES,
    DEVICE_STREAM,
    LIVE_SOCKET,
    WEBSOCKETS,
    Case,
    Cell,
    route_template,
)
from ._authz_support import (
    CALLERS,
    DEAD_CREDENTIALS,
    UNSAFE,
    World,
    build_world,
    credentials,
    expected_status,
)
from .conftest import FULL

pytestmark = pytest.mark.anyio

_n = itertools.count(1_000_000)  # unique values across cells (the rows' own counter is lower)
SEQ_BASE = 1_000_000  # a chunk's seq is n - SEQ_BASE: unique, and near the trial's newest
# (the server takes a new seq at most 10 000 past it, services/chunk_store.MAX_SEQ_AHEAD)


def served_routes(app: FastAPI) -> tuple[set[tuple[str, str]], set[str]]:
    """Every (method, path) the app answers over HTTP, and every WebSocket path."""
    http: set[tuple[str, str]] = set()
    sockets: set[str] = set()

    def walk(routes: list[Any], prefix: str) -> None:
        for route in routes:
            original = getattr(route, "original_router", None)
            if original is not None:  # an included router
                walk(original.routes, prefix + route.include_context.prefix)
            elif isinstance(route, APIWebSocketRoute):
                sockets.add(prefix + route.path)
            elif isinstance(route, APIRoute) or hasattr(route, "methods"):
                http.update((m, prefix + route.path) for m in route.methods or ())

    walk(app.routes, "")
    return http, sockets


def test_every_route_is_in_the_matrix(tmp_path: Any) -> None:
    app = create_app(Settings(data_dir=tmp_path), migrate=False)
    http, sockets = served_routes(app)
    table = {(case.method, route_template(case.path)) for case in CASES}
    assert http - table == set(), "routes without a row in the authorization matrix"
    assert table - http == set(), "rows of routes the app does not serve"
    assert sockets == set(WEBSOCKETS)
    documented = {
        (method.upper(), path)
        for path, operations in app.openapi()["paths"].items()
        if path.startswith(API)
        for method in operations
    }
    assert documented == {row for row in table if row[1].startswith(API)}


# Tables whose row counts prove that a refused write wrote nothing.
WRITTEN = (
    models.SubjectRow,
    models.DeviceRow,
    models.VisitSessionRow,
    models.TrialRow,
    models.SampleChunkRow,
    models.LabelRow,
    models.LabelEditRow,
    models.ThresholdSetRow,
    models.TuningJobRow,
    models.PersonalizationRunRow,
    models.PersonalizationStepRow,
    models.AuditEventRow,
)


@dataclass
class Tally:
    """Figures of a matrix run (printed for docs/reliability.md)."""

    requests: int = 0
    refused: int = 0
    refused_writes_checked: int = 0
    by_status: dict[int, int] = field(default_factory=dict)
    started_jobs: list[int] = field(default_factory=list, repr=False)  # jobs the cells started
    headers: dict[str, dict[str, str]] = field(default_factory=dict, repr=False)  # by caller


async def _settle(api: Api, job_ids: list[int], *, timeout_s: float = 300.0) -> None:
    """Wait until the tuning jobs the matrix started have finished writing (their results)."""
    deadline = time.monotonic() + timeout_s
    while True:
        with api.db() as s:
            jobs = [s.get(models.TuningJobRow, job_id) for job_id in job_ids]
            if all(job is not None and job.status in FINISHED for job in jobs):
                return
        assert time.monotonic() < deadline, "the matrix's tuning jobs did not finish"
        await asyncio.sleep(0.1)


@pytest.fixture
async def api(settings: Settings) -> AsyncIterator[Api]:
    """The app with tuning jobs in threads (the matrix starts some), exploration trials on."""
    on = {"job_pool": "thread", "exploration_trials": True}
    async with serving(settings.model_copy(update=on)) as running:
        yield running


def callers_of(index: int) -> tuple[str, ...]:
    """Every caller (full run), or the live ones, anonymous and one other dead credential in
    turn (quick)."""
    if FULL:
        return CALLERS
    live = tuple(c for c in CALLERS if c not in DEAD_CREDENTIALS)
    others = tuple(c for c in DEAD_CREDENTIALS if c != "anonymous")
    return (*live, "anonymous", others[index % len(others)])


def unreadable(response: Response) -> str | None:
    """Why an error response is not one readable sentence (``{"detail": "…."}``), if it is not."""
    is_json = response.headers.get("content-type", "").startswith("application/json")
    body = response.json() if response.content and is_json else {}
    if set(body) != {"detail"} or not str(body["detail"]).endswith("."):
        return f"not one readable sentence: {response.text[:200]}"
    return None


def _with_cell(world: World, cell: Cell) -> World:
    """The world with the cell's own objects (a body can name the cell's session)."""
    own = {k: v for k, v in cell.params.items() if k in vars(world)}
    return dataclasses.replace(world, **own)


async def _run_cell(api: Api, world: World, case: Case, caller: str, tally: Tally) -> str | None:
    """Send one request; the mismatch, if any, as a line of the failure message."""
    n = next(_n)
    with api.db() as s:
        cell = case.cell(s, world)
        if case.path.endswith("/logout"):  # it spends the credentials: fresh ones for it
            headers = credentials(s, world, caller) | cell.headers
        else:
            if caller not in tally.headers:
                tally.headers[caller] = credentials(s, world, caller)
            headers = tally.headers[caller] | cell.headers
    expected = expected_status(case.rule, case.ok, case.method, caller)
    checks_writes = case.method in UNSAFE and expected in (401, 403)
    if checks_writes:
        await _settle(api, tally.started_jobs)  # a running job writes; a refused cell must not
        with api.db() as s:
            before = count_rows(s, *WRITTEN)
    values = vars(world) | {"seq": n - SEQ_BASE} | cell.params
    response = await api.client.request(
        case.method,
        case.path.format(**values),
        headers=headers,
        json=case.json(_with_cell(world, cell), n) if case.json else None,
        data=case.form(world, n) if case.form else None,
        files=case.files(world, n) if case.files else None,
    )
    api.client.cookies.clear()  # a login cell's cookie is not the next caller's
    tally.requests += 1
    status = response.status_code
    if status == 202:
        tally.started_jobs.append(response.json()["id"])
    tally.by_status[status] = tally.by_status.get(status, 0) + 1
    problem = unreadable(response) if status >= 400 else None
    if status in (401, 403):
        tally.refused += 1
    if checks_writes:
        tally.refused_writes_checked += 1
        with api.db() as s:
            if count_rows(s, *WRITTEN) != before:
                problem = "a refused write changed the database"
    if status != expected:
        problem = f"{status} (expected {expected}) {response.text[:200]}"
    return None if problem is None else f"{case.method} {case.path} as {caller}: {problem}"


async def test_authorization_matrix(api: Api) -> None:
    with api.db() as s:
        world = build_world(s)
    tally = Tally()
    mismatches = []
    for index, case in enumerate(CASES):
        for caller in callers_of(index):
            mismatch = await _run_cell(api, world, case, caller, tally)
            if mismatch is not None:
                mismatches.append(mismatch)
    print(f"authorization matrix: {tally}")  # noqa: T201 (the figure for docs/reliability.md)
    assert not mismatches, "\n".join(mismatches)


def test_the_quick_matrix_still_tries_every_dead_credential() -> None:
    tried = {c for index in range(len(CASES)) for c in callers_of(index)}
    assert tried == set(CALLERS)
    assert all("anonymous" in callers_of(index) for index in range(len(CASES)))


# Routes called by each caller in turn on one object (the first to pass changes it): the
# callers who pass authorization meet the object's state (409, or 428 without If-Match),
# the others are refused first. Callers: anonymous, observer, clinician, admin, A, B.
SEQUENCE_CALLERS = ("anonymous", "observer", "clinician", "admin", "device_a", "device_b")
SEQUENCES = {
    # the observer ends the session; the clinician and the admin then find it ended already
    "/sessions/{session_id}/end": (401, 200, 409, 409, 401, 401),
    # no If-Match: a clinician passes authorization and gets 428 (the rules: test_tuning_flow)
    "/threshold-sets/{set_id}/approve": (401, 403, 428, 428, 401, 401),
    # the clinician rejects the proposed set; the admin then finds it rejected already
    "/threshold-sets/{set_id}/reject": (401, 403, 200, 409, 401, 401),
    "/tuning-jobs/{job_id}/cancel": (401, 403, 200, 409, 401, 401),
    # the clinician stops the run; the admin then finds it ended already
    "/personalization-runs/{run_id}/stop": (401, 403, 200, 409, 401, 401),
}


async def test_authorization_is_decided_before_the_object_state(api: Api) -> None:
    with api.db() as s:
        world = build_world(s)
    mismatches = []
    for path, statuses in SEQUENCES.items():
        (case,) = (c for c in CASES if c.method == "POST" and c.path == API + path)
        with api.db() as s:
            params = case.cell(s, world).params  # not its headers: approve goes without If-Match
        for caller, expected in zip(SEQUENCE_CALLERS, statuses, strict=True):
            n = next(_n)
            with api.db() as s:
                headers = credentials(s, world, caller)
            response = await api.client.post(
                case.path.format(**(vars(world) | params)),
                headers=headers,
                json=case.json(world, n) if case.json else None,
            )
            problem = unreadable(response) if response.status_code >= 400 else None
            if response.status_code != expected:
                problem = f"{response.status_code} (expected {expected}) {response.text[:200]}"
            if problem is not None:
                mismatches.append(f"POST {path} as {caller}: {problem}")
    assert not mismatches, "\n".join(mismatches)


@pytest.fixture
def socket_client(settings: Settings) -> Iterator[TestClient]:
    """The app served by Starlette's TestClient (it speaks WebSocket)."""
    with TestClient(create_app(settings, migrate=True)) as client:
        yield client


def test_live_socket_matrix(socket_client: TestClient) -> None:
    factory = socket_client.app.state.sessions  # type: ignore[attr-defined]
    with transaction(factory) as s:
        world = build_world(s)
    path, rule = LIVE_SOCKET, WEBSOCKETS[LIVE_SOCKET]
    mismatches = []
    for caller in CALLERS:
        with transaction(factory) as s:
            headers = credentials(s, world, caller)
        expected = expected_status(rule, 200, "GET", caller)
        with socket_client.websocket_connect(
            path.format(trial_id=world.trial_id), headers=headers
        ) as ws:
            try:
                got = 200 if ws.receive_json().get("type") == "hello" else -1
            except WebSocketDisconnect as closed:
                got = {4401: 401, 4403: 403}.get(closed.code, closed.code)
        if got != expected:
            mismatches.append(f"live socket as {caller}: {got} (expected {expected})")
    assert not mismatches, "\n".join(mismatches)


def test_device_stream_matrix(socket_client: TestClient) -> None:
    """Every caller streams one chunk to device A's recording trial: only A's is stored."""
    factory = socket_client.app.state.sessions  # type: ignore[attr-defined]
    with transaction(factory) as s:
        world = build_world(s)
        before = count_rows(s, models.SampleChunkRow)
    mismatches, stored = [], 0
    for caller in CALLERS:
        with transaction(factory) as s:
            headers = credentials(s, world, caller)
        expected = expected_status(WEBSOCKETS[DEVICE_STREAM], 201, "PUT", caller)
        seq = next(_n) - SEQ_BASE
        body = binary_chunk(1.0 + seq * 0.02, 100.0, [1.0, 2.0], [0.0, 0.1])
        with socket_client.websocket_connect(DEVICE_STREAM, headers=headers) as ws:
            try:
                ws.send_bytes(encode_frame(world.recording_trial_id, seq, body))
                got = ws.receive_json()["status"]
            except WebSocketDisconnect as closed:
                got = {4401: 401}.get(closed.code, closed.code)
        stored += got == 201
        if got != expected:
            mismatches.append(f"device stream as {caller}: {got} (expected {expected})")
    assert not mismatches, "\n".join(mismatches)
    with transaction(factory) as s:
        after = count_rows(s, models.SampleChunkRow)
    assert after["sample_chunks"] == before["sample_chunks"] + stored == 1 + before["sample_chunks"]


# --- Object level: a device touches only its own trials and twin ---------------------------


async def test_device_b_cannot_touch_device_a_trials_or_twin(api: Api) -> None:
    with api.db() as s:
        world = build_world(s)
        clinician = make_user(s, role="clinician")
        other, other_token = make_device(s)
        # a trial of a session without a device, and one of device B's own session
        loose = VisitSessionRow(subject_id=world.subject_id, created_by=clinician.id)
        s.add(loose)
        s.flush()
        loose_trial = new_trial(s, visit=loose, status="recording").id
    device_a, device_b = bearer(world.device_a_token), bearer(other_token)
    url = f"{API}/device/trials/{{}}/chunks/{{}}"
    chunk = {"t0": 1.0, "sample_rate_hz": 100, "thigh_angle_deg": [1.0, 2.0], "grf": [0.0, 0.1]}
    binary = binary_chunk(1.0, 100.0, [1.0, 2.0], [0.0, 0.1])
    octet = {"Content-Type": "application/octet-stream"}
    with api.db() as s:
        before = count_rows(s, models.SampleChunkRow)
    for seq in range(3):  # B on A's trial, JSON and binary; A and B on a trial of no device
        attempts = [
            await api.client.put(
                url.format(world.recording_trial_id, seq), json=chunk, headers=device_b
            ),
            await api.client.put(
                url.format(world.recording_trial_id, seq), content=binary, headers=device_b | octet
            ),
            await api.client.put(url.format(loose_trial, seq), json=chunk, headers=device_a),
            await api.client.put(url.format(loose_trial, seq), json=chunk, headers=device_b),
        ]
        assert [r.status_code for r in attempts] == [403] * 4, [r.text for r in attempts]
    assert (
        await api.client.put(url.format(10**9, 0), json=chunk, headers=device_b)
    ).status_code == 404
    with api.db() as s:
        assert count_rows(s, models.SampleChunkRow) == before

    # each device reads and reports its own twin only
    report = {"firmware": "fw-b", "recording_trial_id": world.recording_trial_id}
    assert (
        await api.client.post(f"{API}/device/state/reported", json=report, headers=device_b)
    ).status_code == 200
    twin_a = (await api.client.get(f"{API}/device/state", headers=device_a)).json()
    twin_b = (await api.client.get(f"{API}/device/state", headers=device_b)).json()
    assert twin_a["desired"]["session_id"] == world.session_id
    assert twin_a["reported"] is None  # B's report is B's
    assert twin_b["desired"] == {"threshold_set": None, "session_id": None, "active_trial": None}
    assert twin_b["device_serial"] == other.serial


async def test_tuning_on_another_subjects_trials_is_refused(api: Api) -> None:
    with api.db() as s:
        world = build_world(s)
        stranger = make_subject(s, code="S-REL-02")
        token = make_token(s, make_user(s, role="clinician"))
    for field_name in ("train_trial_ids", "eval_trial_ids"):
        body = {"method": "sba", "pair": "W-S", field_name: [world.trial_id]}
        response = await api.client.post(
            f"{API}/subjects/{stranger.id}/tuning-jobs", json=body, headers=bearer(token)
        )
        assert response.status_code == 422, response.text
        assert "not trials of subject S-REL-02" in response.json()["detail"]
    with api.db() as s:
        assert count_rows(s, models.TuningJobRow)["tuning_jobs"] == 1  # the world's done job


# --- Mass assignment: privileged fields in bodies are refused, never applied -----------------

PRIVILEGED = (
    "id",
    "role",
    "active",
    "status",
    "approved",
    "approved_by",
    "approved_at",
    "created_by",
    "created_at",
    "user_id",
    "device_id",
    "subject_id",
    "token",
    "token_hash",
    "password_hash",
    "version",
    "signature",
    "deleted_at",
    "is_admin",
)


def _json_operations(app: FastAPI) -> dict[tuple[str, str], set[str]]:
    """(method, path) of every operation with a JSON body, with the body's own field names."""
    spec = app.openapi()
    schemas = spec["components"]["schemas"]
    found = {}
    for path, operations in spec["paths"].items():
        for method, operation in operations.items():
            content = operation.get("requestBody", {}).get("content", {})
            if "application/json" in content:
                schema = content["application/json"]["schema"]
                if "$ref" in schema:  # else inline (the chunk upload, which has two media types)
                    schema = schemas[schema["$ref"].rsplit("/", 1)[-1]]
                found[(method.upper(), path)] = set(schema.get("properties", {}))
    return found


async def test_privileged_fields_in_any_json_body_are_refused(api: Api) -> None:
    operations = _json_operations(api.app)
    cases = {(c.method, route_template(c.path)): c for c in CASES if c.json is not None}
    assert set(operations) == set(cases), "JSON operations without a body in the matrix"
    with api.db() as s:
        world = build_world(s)
        admin = bearer(make_token(s, make_user(s, role="admin")))
    tried = 0
    counts_after_setup: dict[str, int] = {}
    for index, (key, case) in enumerate(cases.items()):
        who = bearer(world.device_a_token) if key[1].startswith(API + "/device/") else admin
        names = sorted(set(PRIVILEGED) - operations[key])
        if not FULL:  # four fields per route, taken in turn (the full run: all of them)
            names = [names[(4 * index + i) % len(names)] for i in range(4)]
        for name in names:
            with api.db() as s:
                cell = case.cell(s, world)
                counts_after_setup = count_rows(s, *WRITTEN, models.UserRow, models.AuthTokenRow)
            n = next(_n)
            body = case.json(world, n) | {name: "admin" if name == "role" else 1}
            response = await api.client.request(
                case.method,
                case.path.format(**(vars(world) | {"seq": n - SEQ_BASE} | cell.params)),
                json=body,
                headers=who | cell.headers,
            )
            tried += 1
            assert response.status_code == 422, (key, name, response.text)
            assert f"'{name}' is not a known field" in response.json()["detail"], response.text
            with api.db() as s:
                assert (
                    count_rows(s, *WRITTEN, models.UserRow, models.AuthTokenRow)
                    == counts_after_setup
                )
    print(f"mass assignment: {tried} bodies with a privileged field, all 422")  # noqa: T201
    assert tried >= 4 * len(cases)


async def test_declared_privileged_fields_need_the_privilege(api: Api) -> None:
    """role and active are fields of /users (admin); no other role can set them anywhere."""
    with api.db() as s:
        clinician = make_user(s, role="clinician")
        token = bearer(make_token(s, clinician))
        clinician_id = clinician.id
    for method, path, body in [
        ("PATCH", f"/users/{clinician_id}", {"role": "admin"}),
        (
            "POST",
            "/users",
            {"email": "rel-x@clinic.example", "role": "admin", "password": "correct horse battery"},
        ),
        ("PATCH", "/auth/me", {"role": "admin"}),
        ("PATCH", "/auth/me", {"active": True}),
    ]:
        response = await api.client.request(method, API + path, json=body, headers=token)
        assert response.status_code in (403, 422), response.text
    me = (await api.client.get(f"{API}/auth/me", headers=token)).json()
    assert me["role"] == "clinician"


# --- Token reuse: logout, expiry, rotation, demotion -----------------------------------------


async def test_tokens_are_dead_after_logout(api: Api) -> None:
    with api.db() as s:
        user = make_user(s, role="clinician")
    form = {"username": user.email, "password": PASSWORD}
    token = (await api.client.post(f"{API}/auth/token", data=form)).json()["access_token"]
    assert (await api.client.post(f"{API}/auth/logout", headers=bearer(token))).status_code == 204
    for method, path in [("GET", "/auth/me"), ("POST", "/subjects"), ("POST", "/auth/logout")]:
        again = await api.client.request(method, API + path, headers=bearer(token), json={})
        assert again.status_code == 401, again.text
        assert again.json()["detail"] == "This session was logged out; log in again."

    login = await api.client.post(
        f"{API}/auth/login", json={"email": user.email, "password": PASSWORD}
    )
    csrf = {"X-CSRF-Token": login.json()["csrf_token"]}
    cookie = {"Cookie": f"exotune_session={login.cookies['exotune_session']}"}
    api.client.cookies.clear()
    assert (await api.client.post(f"{API}/auth/logout", headers=cookie | csrf)).status_code == 204
    again = await api.client.get(f"{API}/auth/me", headers=cookie)
    assert again.status_code == 401
    assert again.json()["detail"] == "This session was logged out; log in again."


async def test_sessions_and_tokens_expire_when_their_stored_expiry_passes(api: Api) -> None:
    with api.db() as s:
        user = make_user(s, role="clinician")
    login = await api.client.post(
        f"{API}/auth/login", json={"email": user.email, "password": PASSWORD}
    )
    cookie = {"Cookie": f"exotune_session={login.cookies['exotune_session']}"}
    api.client.cookies.clear()
    form = {"username": user.email, "password": PASSWORD}
    token = (await api.client.post(f"{API}/auth/token", data=form)).json()["access_token"]
    for headers in (cookie, bearer(token)):
        assert (await api.client.get(f"{API}/auth/me", headers=headers)).status_code == 200
    with api.db() as s:  # the stored expiry moves into the past instead of the test waiting
        for row in s.query(models.AuthTokenRow).filter_by(user_id=user.id):
            row.expires_at = row.created_at
    for headers in (cookie, bearer(token)):
        expired = await api.client.get(f"{API}/auth/me", headers=headers)
        assert expired.status_code == 401
        assert expired.json()["detail"] == "This session has expired; log in again."


async def test_a_rotated_device_token_is_dead_everywhere_at_once(api: Api) -> None:
    with api.db() as s:
        world = build_world(s)
        admin = bearer(make_token(s, make_user(s, role="admin")))
    old = bearer(world.device_a_token)
    rotated = await api.client.post(
        f"{API}/devices/{world.device_a_id}/rotate-token", headers=admin
    )
    new = bearer(rotated.json()["token"])
    chunk = {"t0": 1.0, "sample_rate_hz": 100, "thigh_angle_deg": [1.0], "grf": [0.0]}
    put = f"{API}/device/trials/{world.recording_trial_id}/chunks/0"
    for headers, ok in ((old, False), (new, True)):
        answers = [
            await api.client.put(put, json=chunk, headers=headers),
            await api.client.get(f"{API}/device/state", headers=headers),
            await api.client.post(
                f"{API}/device/state/reported", json={"firmware": "f"}, headers=headers
            ),
        ]
        statuses = [r.status_code for r in answers]
        assert statuses == ([201, 200, 200] if ok else [401, 401, 401]), statuses


async def test_a_long_poll_waiting_with_a_rotated_token_gets_no_new_document(api: Api) -> None:
    """The old token's waiting request must not receive the document approved after rotation."""
    with api.db() as s:
        world = build_world(s)
        admin = bearer(make_token(s, make_user(s, role="admin")))
    old = bearer(world.device_a_token)
    first = await api.client.get(f"{API}/device/state", headers=old)
    waiting = asyncio.create_task(
        api.client.get(
            f"{API}/device/state",
            params={"wait": 20},
            headers=old | {"If-None-Match": first.headers["etag"]},
        )
    )
    hub = api.app.state.twin_hub
    deadline = time.monotonic() + 20
    while not hub._deadlines[world.device_a_id]:  # until it waits (it passed its first look)
        assert time.monotonic() < deadline, "the long-poll did not start waiting"
        await asyncio.sleep(0.02)
    rotated = await api.client.post(
        f"{API}/devices/{world.device_a_id}/rotate-token", headers=admin
    )
    assert rotated.status_code == 200
    proposed = await api.client.post(
        f"{API}/subjects/{world.subject_id}/threshold-sets",
        json={"thresholds": {"W-S": 21.0}},
        headers=admin,
    )
    approved = await api.client.post(
        f"{API}/threshold-sets/{proposed.json()['id']}/approve",
        json={"password": PASSWORD, "meaning": "approved for use"} | acknowledging(proposed.json()),
        headers=admin | {"If-Match": proposed.headers["etag"]},
    )
    assert approved.status_code == 200, approved.text
    answer = await asyncio.wait_for(waiting, timeout=30)
    assert answer.status_code == 401, answer.text  # not 200 with the new signed document


async def test_a_demoted_clinician_cannot_approve_with_the_old_token(api: Api) -> None:
    with api.db() as s:
        world = build_world(s)
        admin = bearer(make_token(s, make_user(s, role="admin")))
        clinician = make_user(s, role="clinician")
        token, clinician_id = bearer(make_token(s, clinician)), clinician.id
    proposed = await api.client.post(
        f"{API}/subjects/{world.subject_id}/threshold-sets",
        json={"thresholds": {"W-S": 22.0}},
        headers=token,
    )
    assert proposed.status_code == 201
    demoted = await api.client.patch(
        f"{API}/users/{clinician_id}", json={"role": "observer"}, headers=admin
    )
    assert demoted.status_code == 200
    approve = await api.client.post(
        f"{API}/threshold-sets/{proposed.json()['id']}/approve",
        json={"password": PASSWORD, "meaning": "approved for use"},
        headers=token | {"If-Match": proposed.headers["etag"]},
    )
    assert approve.status_code == 403, approve.text
    with api.db() as s:
        assert s.get(models.ThresholdSetRow, proposed.json()["id"]).status == "proposed"  # type: ignore[union-attr]


async def test_a_trial_file_of_another_subject_is_refused(api: Api) -> None:
    with api.db() as s:
        world = build_world(s)
        make_subject(s, code="S-REL-02")
        token = bearer(make_token(s, make_user(s, role="clinician")))
        before = count_rows(s, models.TrialRow, models.LabelRow)
    csv = trial_csv("S-REL-02", n=300).encode()
    response = await api.client.post(
        f"{API}/sessions/{world.session_id}/trials/import",
        files={"file": ("other.csv", csv)},
        headers=token,
    )
    assert response.status_code == 422, response.text
    assert "of subject 'S-REL-02'" in response.json()["detail"]
    with api.db() as s:
        assert count_rows(s, models.TrialRow, models.LabelRow) == before
