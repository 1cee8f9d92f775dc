"""Bad input per endpoint: a readable 4xx ``detail`` and nothing written."""

from __future__ import annotations

from collections.abc import AsyncIterator
from typing import Any

import pytest

from exotune.server.db.models import AuditEvent, AuthToken, Device, LoginFailure, Subject, User
from exotune.server.settings import Settings

from .factories import count_rows, make_subject, make_token, make_user
from .helpers import API, Api, bearer, serving

pytestmark = pytest.mark.anyio

TABLES = (User, AuthToken, LoginFailure, Subject, Device, AuditEvent)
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
        ("'weight_kg'", "greater than 0"),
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
        before = count_rows(s, *TABLES)
    problems = []
    for method, path, kwargs, status, words in CASES:
        request = dict(kwargs)
        request["headers"] = headers | request.get("headers", {})
        response = await api.client.request(method, API + path.format(sid=sid), **request)
        try:
            assert_readable(response, status, words)
        except AssertionError as exc:
            problems.append(f"{method} {path} {kwargs}: {exc}")
    assert not problems, "\n".join(problems)
    with api.db() as s:
        assert count_rows(s, *TABLES) == before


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
