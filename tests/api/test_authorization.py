"""Authorization matrix: every endpoint × {anonymous, observer, clinician, admin, device}."""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pytest

from exotune.server.app import create_app
from exotune.server.settings import Settings

from .factories import PASSWORD, make_device, make_subject, make_token, make_user
from .helpers import API, Api, bearer

pytestmark = pytest.mark.anyio

CALLERS = ("anonymous", "observer", "clinician", "admin", "device")
LOGIN_EMAIL = "matrix@clinic.example"
_n = itertools.count(1)


@dataclass(frozen=True)
class Case:
    """One endpoint and the status each caller must get."""

    method: str
    path: str
    expected: tuple[int, int, int, int, int]  # in the order of CALLERS
    json: Callable[[int], dict[str, Any]] | None = None
    form: Callable[[int], dict[str, str]] | None = None


PUBLIC = (200, 200, 200, 200, 200)
ANY_USER = (401, 200, 200, 200, 401)
CLINICIAN = (401, 403, 201, 201, 401)
ADMIN = (401, 403, 403, 200, 401)
ADMIN_CREATES = (401, 403, 403, 201, 401)

CASES = [
    Case(
        "POST",
        "/auth/token",
        PUBLIC,
        form=lambda _n: {"username": LOGIN_EMAIL, "password": PASSWORD},
    ),
    Case(
        "POST", "/auth/login", PUBLIC, json=lambda _n: {"email": LOGIN_EMAIL, "password": PASSWORD}
    ),
    Case("POST", "/auth/logout", (401, 204, 204, 204, 401)),
    Case("GET", "/auth/me", ANY_USER),
    Case("GET", "/users", ADMIN),
    Case(
        "POST",
        "/users",
        ADMIN_CREATES,
        json=lambda n: {"email": f"u{n}@clinic.example", "role": "observer", "password": "x" * 12},
    ),
    Case("POST", "/subjects", CLINICIAN, json=lambda n: {"code": f"M-{n}", "exo_model": "ewalk"}),
    Case("GET", "/subjects", ANY_USER),
    Case("GET", "/subjects/{subject_id}", ANY_USER),
    Case(
        "PATCH",
        "/subjects/{subject_id}",
        (401, 403, 200, 200, 401),
        json=lambda n: {"notes": f"note {n}"},
    ),
    Case(
        "POST", "/devices", ADMIN_CREATES, json=lambda n: {"serial": f"D-{n}", "exo_model": "other"}
    ),
    Case("GET", "/devices", ANY_USER),
    Case("POST", "/devices/{device_id}/rotate-token", ADMIN),
    Case("GET", "/audit", ADMIN),
]


def test_every_documented_route_is_in_the_matrix(settings: Settings) -> None:
    paths = create_app(settings, migrate=False).openapi()["paths"]
    routes = {
        (method.upper(), path.removeprefix(API))
        for path, operations in paths.items()
        if path.startswith(API)
        for method in operations
    }
    assert routes == {(c.method, c.path) for c in CASES}


def credentials(api: Api, caller: str) -> dict[str, str]:
    """Fresh credentials per request: logout and rotation must not spoil the next cell."""
    if caller == "anonymous":
        return {}
    with api.db() as s:
        if caller == "device":
            return bearer(make_device(s)[1])
        return bearer(make_token(s, make_user(s, role=caller)))


async def test_authorization_matrix(api: Api) -> None:
    with api.db() as s:
        make_user(s, email=LOGIN_EMAIL)
        ids = {"subject_id": make_subject(s).id, "device_id": make_device(s)[0].id}
    mismatches = []
    for case in CASES:
        for caller, expected in zip(CALLERS, case.expected, strict=True):
            n = next(_n)
            response = await api.client.request(
                case.method,
                API + case.path.format(**ids),
                headers=credentials(api, caller),
                json=case.json(n) if case.json else None,
                data=case.form(n) if case.form else None,
            )
            api.client.cookies.clear()  # the login cell's session cookie is not the next caller's
            body = response.json() if response.content else {}
            if response.status_code >= 400:
                assert set(body) == {"detail"}, body
                assert body["detail"].endswith("."), body
            if response.status_code != expected:
                mismatches.append(
                    f"{case.method} {case.path} as {caller}: {response.status_code} "
                    f"(expected {expected}) {body}"
                )
    assert not mismatches, "\n".join(mismatches)
