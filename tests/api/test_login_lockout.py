"""Lockout by account and address, growing waits, refused logins counted (issue 17, finding 8).

Before: five wrong logins for an email from any address locked that account for 15 minutes
(its owner's right password from their own address got 429), and every refused attempt was
a hash-chained audit entry under the chain's global lock (100 in 0.9 s). Now failures block
the (email, client) pair with waits that double, a client whatever the emails, and an account
only at a far higher count from all addresses together; a block's refusals are one
``auth.login_blocked`` entry and one count (services/login_throttle.py). SQLite and PostgreSQL.

Two addresses in-process: the test client's peer is 127.0.0.1, trusted as a proxy here, so
its ``X-Forwarded-For`` is the client (tests/api/test_proxy_trust.py). Time passes by moving
the stored failures into the past, never by waiting.
"""

from __future__ import annotations

import asyncio
from datetime import timedelta
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from exotune.server.db.models import AuditEventRow, LoginFailureRow, LoginRefusalRow
from exotune.server.services.audit import verify_chain
from exotune.server.settings import Settings

from .factories import PASSWORD, make_user
from .helpers import API, Api, serving

pytestmark = pytest.mark.anyio
ATTACKER, OWNER = "203.0.113.66", "198.51.100.7"


def _trusting(settings: Settings, **changes: Any) -> Settings:
    return settings.model_copy(update={"trusted_proxies": "127.0.0.1"} | changes)


def _user(api: Api) -> str:
    with api.db() as s:
        return make_user(s, role="clinician").email


async def _login(api: Api, email: str, password: str, address: str | None = None) -> httpx.Response:
    headers = {} if address is None else {"X-Forwarded-For": address}
    return await api.client.post(
        f"{API}/auth/token", data={"username": email, "password": password}, headers=headers
    )


def _wait_s(response: httpx.Response) -> int:
    assert response.status_code == 429, response.text
    assert "Too many failed logins" in response.json()["detail"]
    return int(response.headers["Retry-After"])


def _let_pass(api: Api, seconds: float) -> None:
    """As if ``seconds`` had passed since every failure."""
    with api.db() as s:
        for row in s.scalars(select(LoginFailureRow)):
            row.at -= timedelta(seconds=seconds)


def _entries(api: Api, action: str) -> list[dict[str, Any]]:
    with api.db() as s:
        query = select(AuditEventRow.after).where(AuditEventRow.action == action)
        return [dict(e or {}) for e in s.scalars(query.order_by(AuditEventRow.id))]


async def test_an_attacker_elsewhere_locks_out_only_their_own_address(settings: Settings) -> None:
    async with serving(_trusting(settings)) as api:
        email = _user(api)
        for _ in range(settings.login_max_failures):
            assert (await _login(api, email, "a guess", ATTACKER)).status_code == 401
        assert _wait_s(await _login(api, email, PASSWORD, ATTACKER)) >= 1
        # The owner at their own address gets in with the right password (was 429).
        assert (await _login(api, email, PASSWORD, OWNER)).status_code == 200
        # and that does not let the attacker's address in.
        assert _wait_s(await _login(api, email, PASSWORD, ATTACKER)) >= 1


async def test_each_further_failure_of_a_pair_doubles_its_wait_up_to_the_window(
    settings: Settings,
) -> None:
    strict = settings.model_copy(
        update={"login_max_failures": 2, "login_lockout_base_s": 100, "login_window_s": 1000}
    )
    async with serving(strict) as api:
        email = _user(api)
        for _ in range(2):
            assert (await _login(api, email, "a guess")).status_code == 401
        waits = [_wait_s(await _login(api, email, "a guess"))]
        for _ in range(4):
            _let_pass(api, waits[-1] + 1)  # one try after each wait (gaps within the window)
            assert (await _login(api, email, "a guess")).status_code == 401
            waits.append(_wait_s(await _login(api, email, PASSWORD)))
        # One try per longest wait keeps the run going: the wait stays the window's.
        _let_pass(api, 1001)
        assert (await _login(api, email, "a guess")).status_code == 401
        assert 500 < _wait_s(await _login(api, email, "a guess")) <= 1000
        # Twice the window without a failure ends the run: the limit's tries again, then base.
        _let_pass(api, 2001)
        for _ in range(2):
            assert (await _login(api, email, "a guess")).status_code == 401
        assert 50 < _wait_s(await _login(api, email, PASSWORD)) <= 100
        _let_pass(api, 101)
        assert (await _login(api, email, PASSWORD)).status_code == 200
        blocked = _entries(api, "auth.login_blocked")
    for wait, expected in zip(waits, [100, 200, 400, 800, 1000], strict=True):
        assert expected / 2 < wait <= expected, waits
    assert [e["scope"] for e in blocked] == ["pair"] * 7  # one entry per block
    assert _entries(api, "auth.logins_refused") == []  # no further refusal in any block


async def test_many_addresses_together_are_slowed_account_wide(settings: Settings) -> None:
    strict = _trusting(
        settings,
        login_max_failures=3,
        login_max_failures_per_account=6,
        login_lockout_base_s=100,
        login_window_s=1000,
    )
    async with serving(strict) as api:
        email = _user(api)
        for i in range(6):  # two failures from each of three addresses: no pair is blocked
            response = await _login(api, email, "a guess", f"203.0.113.{i % 3 + 1}")
            assert response.status_code == 401, response.text
        assert 50 < _wait_s(await _login(api, email, "a guess", "203.0.113.99")) <= 100
        # The price: while the account is blocked, its owner is kept out too.
        assert _wait_s(await _login(api, email, PASSWORD, OWNER)) <= 100
        _let_pass(api, 101)
        assert (await _login(api, email, "a guess", "203.0.113.98")).status_code == 401
        assert 100 < _wait_s(await _login(api, email, "a guess", "203.0.113.97")) <= 200
        blocked = _entries(api, "auth.login_blocked")
        counted = _entries(api, "auth.logins_refused")
    assert [(e["scope"], e["client"]) for e in blocked] == [
        ("account", "203.0.113.99"),
        ("account", "203.0.113.97"),
    ]
    # The first block's second refusal (the owner's) went into one count, at the next login.
    assert [(e["scope"], e["client"], e["refused"]) for e in counted] == [("account", None, 1)]


async def test_100_wrong_logins_write_a_bounded_number_of_entries_counting_all_100(
    settings: Settings,
) -> None:
    async with serving(settings.model_copy(update={"login_lockout_base_s": 600})) as api:
        email = _user(api)
        codes = [(await _login(api, email, f"guess {i}")).status_code for i in range(100)]
        assert codes == [401] * 5 + [429] * 95
        assert len(_entries(api, "auth.login_failed")) == 5
        [blocked] = _entries(api, "auth.login_blocked")
        with api.db() as s:  # the other 94 wait in the block's count, outside the chain
            [pending] = s.scalars(select(LoginRefusalRow)).all()
            assert (pending.scope, pending.refused, pending.reported_at) == ("pair", 94, None)
        # The block ends; the pair's next login carries the count into the trail first.
        _let_pass(api, 601)
        assert (await _login(api, email, PASSWORD)).status_code == 200
        [counted] = _entries(api, "auth.logins_refused")
        with api.db() as s:
            actions = s.scalars(select(AuditEventRow.action).order_by(AuditEventRow.id)).all()
            blocked_id = s.scalar(
                select(AuditEventRow.id).where(AuditEventRow.action == "auth.login_blocked")
            )
            assert verify_chain(s).ok
    assert actions == ["auth.login_failed"] * 5 + [
        "auth.login_blocked",
        "auth.logins_refused",
        "auth.login",
    ]
    assert 300 < blocked.pop("retry_after_s") <= 600
    assert blocked == {"client": "127.0.0.1", "kind": "bearer", "scope": "pair"}
    assert counted["refused"] == 94
    assert counted["first"] <= counted["last"]
    assert (counted["scope"], counted["client"], counted["blocked_entry_id"]) == (
        "pair",
        "127.0.0.1",
        blocked_id,
    )
    assert 5 + 1 + counted["refused"] == 100  # every refused attempt is told


async def test_an_address_spraying_emails_once_blocked_writes_one_entry(settings: Settings) -> None:
    strict = settings.model_copy(update={"login_max_failures_per_client": 3})
    async with serving(strict) as api:
        emails = [f"spray-{i}@clinic.example" for i in range(53)]
        codes = [(await _login(api, email, "a guess")).status_code for email in emails]
        assert codes == [401] * 3 + [429] * 50
        blocked = _entries(api, "auth.login_blocked")
        with api.db() as s:
            [pending] = s.scalars(select(LoginRefusalRow)).all()
    assert [e.get("scope") for e in blocked] == ["client"]  # was 50 entries
    assert (pending.scope, pending.email, pending.client, pending.refused) == (
        "client",
        "",
        "127.0.0.1",
        49,
    )


async def test_concurrent_refusals_of_one_block_are_one_entry_and_an_exact_count(
    settings: Settings,
) -> None:
    relaxed = settings.model_copy(
        update={"login_lockout_base_s": 600, "api_max_inflight_per_caller": 50}
    )
    async with serving(relaxed) as api:
        email = _user(api)
        for _ in range(settings.login_max_failures):
            assert (await _login(api, email, "a guess")).status_code == 401
        answers = await asyncio.gather(*(_login(api, email, "a guess") for _ in range(12)))
        refused = sum(a.status_code == 429 for a in answers)
        blocked = _entries(api, "auth.login_blocked")
        with api.db() as s:
            [pending] = s.scalars(select(LoginRefusalRow)).all()
    assert all(a.status_code in (429, 503) for a in answers), [a.text for a in answers]
    assert len(blocked) == 1
    assert pending.refused == refused - 1
