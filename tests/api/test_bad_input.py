"""Bad input per endpoint: a readable 4xx ``detail`` and nothing written."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any

import pytest

from exotune.server.db.models import (
    AuditEventRow,
    AuthTokenRow,
    DeviceRow,
    LoginFailureRow,
    SubjectRow,
    UserRow,
    VisitSessionRow,
)
from exotune.server.settings import Settings

from .factories import count_rows, make_device, make_subject, make_token, make_user
from .helpers import API, Api, bearer, serving

pytestmark = pytest.mark.anyio

TABLES = (
    UserRow,
    AuthTokenRow,
    LoginFailureRow,
    SubjectRow,
    DeviceRow,
    VisitSessionRow,
    AuditEventRow,
)
JSON = {"Content-Type": "application/json"}
CSV = {"Content-Type": "text/csv"}

# (method, path, request arguments, status, words the detail must contain)
CASES: list[tuple[str, str, dict[str, Any], int, tuple[str, ...]]] = [
    ("POST", "/auth/token", {"data": {"username": "a@b.c"}}, 422, ("'password' is required",)),
    ("POST", "/auth/token", {"json": {"username": "a@b.c", "password": "p"}}, 415, ("form",)),
    ("POST", "/auth/login", {"json": {"email": 5, "password": []}}, 422, ("'email'", "'password'")),
    ("POST", "/auth/login", {"json": {"email": "a@b.c"}}, 422, ("'password' is required",)),
    ("POST", "/auth/login", {"data": {"email": "a@b.c", "password": "p"}}, 415, ("JSON",)),
    ("POST", "/auth/login", {"content": b"[1, 2]", "headers": JSON}, 422, ("JSON object",)),
    ("POST", "/auth/login", {"content": b'{"email": ', "headers": JSON}, 422, ("not valid JSON",)),
    (
        "POST",
        "/users",
        {"json": {"email": "n@clinic.example", "role": "root", "password": "p" * 12}},
        422,
        ("'role'", "'observer', 'clinician' or 'admin'"),
    ),
    ("POST", "/users", {"json": {"role": "admin"}}, 422, ("'email' is required", "'password'")),
    ("PATCH", "/users/{uid}", {"json": {"password": "p" * 12}}, 422, ("'password' is not",)),
    ("PATCH", "/users/{uid}", {"json": {"email": "x@y.example"}}, 422, ("'email' is not a known",)),
    ("PATCH", "/users/{uid}", {"json": {"role": "root"}}, 422, ("'role'", "or 'admin'")),
    ("PATCH", "/users/{uid}", {"json": {"role": None}}, 422, ("role cannot be null",)),
    ("PATCH", "/users/{uid}", {"json": {"active": "maybe"}}, 422, ("'active'", "boolean")),
    ("PATCH", "/users/{uid}", {"json": [True]}, 422, ("JSON object",)),
    ("PATCH", "/users/{uid}", {"data": {"active": "false"}}, 415, ("JSON",)),
    ("PATCH", "/users/me", {"json": {"active": False}}, 422, ("path parameter 'user_id'",)),
    ("GET", "/users/me", {}, 422, ("path parameter 'user_id'",)),
    (
        "POST",
        "/subjects",
        {"json": {"code": "S-1", "exo_model": "ewalk", "height_cm": "tall"}},
        422,
        ("'height_cm'", "number"),
    ),
    (
        "POST",
        "/subjects",
        {"content": b'{"code": "S-1", "exo_model": "ewalk", "height_cm": NaN}', "headers": JSON},
        422,
        ("'height_cm'", "finite"),
    ),
    (
        "POST",
        "/subjects",
        {"json": {"code": "S-1", "exo_model": "ewalk", "weight_kg": -3}},
        422,
        ("'weight_kg'", "greater than or equal to 2"),
    ),
    (
        "POST",
        "/subjects",
        {"json": {"code": "S-1", "exo_model": "ewalk", "name": "Jane Doe"}},
        422,
        ("'name' is not a known field",),
    ),
    ("POST", "/subjects", {"json": {"exo_model": 3}}, 422, ("'code' is required", "'exo_model'")),
    ("POST", "/subjects", {"content": b"code=S-1", "headers": {}}, 415, ("JSON",)),
    ("POST", "/subjects", {"content": b"S-1", "headers": CSV}, 415, ("text/csv",)),
    ("POST", "/subjects", {}, 422, ("request body is required",)),
    ("PATCH", "/subjects/{sid}", {"json": {"code": None}}, 422, ("code cannot be null",)),
    ("PATCH", "/subjects/{sid}", {"json": {"height_cm": [1]}}, 422, ("'height_cm'",)),
    ("PATCH", "/subjects/abc", {"json": {"notes": "x"}}, 422, ("path parameter 'subject_id'",)),
    ("POST", "/devices", {"json": {"serial": "b!", "exo_model": "other"}}, 422, ("'serial'",)),
    ("POST", "/devices", {"json": {"serial": "D-1"}}, 422, ("'exo_model' is required",)),
    ("POST", "/devices/x/rotate-token", {}, 422, ("path parameter 'device_id'",)),
    ("GET", "/subjects", {"params": {"limit": 0}}, 422, ("query parameter 'limit'",)),
    ("GET", "/audit", {"params": {"limit": "many"}}, 422, ("query parameter 'limit'", "integer")),
    ("GET", "/sessions", {"params": {"limit": 1001}}, 422, ("query parameter 'limit'",)),
    ("GET", "/sessions", {"params": {"offset": -1}}, 422, ("query parameter 'offset'",)),
    ("GET", "/sessions", {"params": {"subject_id": "S-1"}}, 422, ("query parameter 'subject_id'",)),
    ("POST", "/sessions/x/end", {}, 422, ("path parameter 'session_id'",)),
    ("GET", "/labels/x/history", {}, 422, ("path parameter 'label_id'",)),
    (
        "GET",
        "/trials/1/labels",
        {"params": {"include_deleted": "perhaps"}},
        422,
        ("query parameter 'include_deleted'", "boolean"),
    ),
    ("GET", "/nowhere", {}, 404, ("no endpoint /api/v1/nowhere",)),
    ("DELETE", "/subjects", {}, 405, ("DELETE is not allowed",)),
]  # fmt: skip


def assert_readable(response: Any, status: int, words: tuple[str, ...] = ()) -> None:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"detail"}, body
    detail = body["detail"]
    assert isinstance(detail, str), detail
    assert detail.endswith("."), detail
    assert "{'" not in detail, detail  # not a dumped error list
    assert "[{" not in detail, detail
    for word in words:
        assert word in detail, detail


async def test_bad_input_is_refused_readably_and_writes_nothing(api: Api) -> None:
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="admin")))
        sid = make_subject(s, code="S-1").id
        uid = make_user(s, role="observer").id
        before = count_rows(s, *TABLES)
    problems = []
    for method, path, kwargs, status, words in CASES:
        request = dict(kwargs)
        request["headers"] = headers | request.get("headers", {})
        response = await api.client.request(method, API + path.format(sid=sid, uid=uid), **request)
        try:
            assert_readable(response, status, words)
        except AssertionError as exc:
            problems.append(f"{method} {path} {kwargs}: {exc}")
    assert not problems, "\n".join(problems)
    with api.db() as s:
        assert count_rows(s, *TABLES) == before


GOOD_REPORT = {"applied_version": None, "firmware": "fw 1"}
# The device's own report (POST /device/state/reported, with a device token).
REPORT_CASES: list[tuple[dict[str, Any], int, tuple[str, ...]]] = [
    ({"json": GOOD_REPORT | {"colour": "red"}}, 422, ("'colour' is not a known field",)),
    ({"json": {"applied_version": 1}}, 422, ("'firmware' is required",)),
    ({"json": GOOD_REPORT | {"applied_version": "two"}}, 422, ("'applied_version'", "integer")),
    ({"json": GOOD_REPORT | {"applied_version": -1}}, 422, ("'applied_version'", "greater than")),
    (
        {"json": GOOD_REPORT | {"applied_version": 2}},
        422,
        ("applied_version and applied_document_hash go together",),
    ),
    (
        {"json": GOOD_REPORT | {"applied_version": 2, "applied_document_hash": "xyz"}},
        422,
        ("'applied_document_hash'",),
    ),
    (
        {"content": b'{"firmware": "f", "battery_pct": NaN}', "headers": JSON},
        422,
        ("'battery_pct'", "finite"),
    ),
    ({"json": GOOD_REPORT | {"battery_pct": 140}}, 422, ("'battery_pct'", "less than")),
    (
        {"json": GOOD_REPORT | {"applied_at": "2026-12-14T19:45:12"}},
        422,
        ("'applied_at'", "timezone"),
    ),
    ({"json": GOOD_REPORT | {"rejected": {"version": 2}}}, 422, ("'rejected.reason' is required",)),
    (
        {"json": GOOD_REPORT | {"rejected": {"reason": "", "at": "2026-12-14T19:45:12Z"}}},
        422,
        ("'rejected.reason'",),
    ),
    ({"json": GOOD_REPORT | {"firmware": ""}}, 422, ("'firmware'",)),
    ({"json": ["fw"]}, 422, ("JSON object",)),
    ({"content": b'{"firmware": ', "headers": JSON}, 422, ("not valid JSON",)),
    ({"content": b"firmware=1", "headers": CSV}, 415, ("JSON",)),
    ({}, 422, ("request body is required",)),
]  # fmt: skip


async def test_bad_device_twin_input_is_refused_readably_and_stores_nothing(api: Api) -> None:
    with api.db() as s:
        device, token = make_device(s)
        before = count_rows(s, *TABLES)
    problems = []
    for kwargs, status, words in REPORT_CASES:
        request = dict(kwargs)
        request["headers"] = bearer(token) | request.get("headers", {})
        response = await api.client.post(f"{API}/device/state/reported", **request)
        try:
            assert_readable(response, status, words)
        except AssertionError as exc:
            problems.append(f"{kwargs}: {exc}")
    for wait, words in (("61", ("'wait'", "less than or equal to 60")), ("soon", ("'wait'",))):
        response = await api.client.get(
            f"{API}/device/state", params={"wait": wait}, headers=bearer(token)
        )
        try:
            assert_readable(response, 422, ("query parameter", *words))
        except AssertionError as exc:
            problems.append(f"wait={wait}: {exc}")
    assert not problems, "\n".join(problems)
    with api.db() as s:
        assert count_rows(s, *TABLES) == before
        stored = s.get(DeviceRow, device.id)
        assert stored is not None
        assert (stored.reported, stored.last_seen_at) == ({}, None)


async def test_oversized_bodies_get_413_before_parsing(settings: Settings) -> None:
    small = settings.model_copy(update={"max_body_bytes": 1024})
    async with serving(small) as api:
        with api.db() as s:
            headers = bearer(make_token(s, make_user(s, role="clinician")))
            before = count_rows(s, *TABLES)
        body = {"code": "S-big", "exo_model": "ewalk", "notes": "x" * 2000}
        declared = await api.client.post(f"{API}/subjects", json=body, headers=headers)
        assert_readable(declared, 413, ("too large", "1024 bytes"))

        async def chunks() -> AsyncIterator[bytes]:  # no Content-Length: counted as it streams
            yield b'{"code": "S-big", "exo_model": "ewalk", "notes": "'
            for _ in range(10):
                yield b"y" * 200
            yield b'"}'

        streamed = await api.client.post(
            f"{API}/subjects", content=chunks(), headers=headers | JSON
        )
        assert_readable(streamed, 413, ("too large",))
        login = await api.client.post(
            f"{API}/auth/login", json={"email": "a@b.c", "password": "p" * 2000}
        )
        assert_readable(login, 413)
        # Under the limit the same endpoint works.
        ok = await api.client.post(
            f"{API}/subjects", json=body | {"notes": "short"}, headers=headers
        )
        assert ok.status_code == 201
        with api.db() as s:
            after = count_rows(s, *TABLES)
    assert after == before | {"subjects": 1, "audit_events": 1}


async def test_bad_content_length_is_refused(api: Api) -> None:
    response = await api.client.post(
        f"{API}/auth/login", content=b"{}", headers={"Content-Length": "lots", **JSON}
    )
    assert_readable(response, 400, ("Content-Length",))
