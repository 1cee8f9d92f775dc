"""The login throttle under concurrency and stolen sessions (review findings H2, M1–M3, L1).

SQLite and PostgreSQL. Concurrent requests really overlap (tests/api/test_approval_race.py):
each runs in its own threadpool thread on its own connection, and argon2 releases the GIL.

Before: 8 concurrent wrong logins of one pair were all password-checked (limit 5), and so were
8 wrong current passwords or signatures; a stolen session rotating addresses was never ended;
an observer at a blocked address chained one audit entry per refused password change; a login
racing a password change kept a live token; a refused change said ``session_ended: true``
when the session stayed open. Two addresses in-process: the peer 127.0.0.1 is trusted as a
proxy, so ``X-Forwarded-For`` is the client (tests/api/test_proxy_trust.py).
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from datetime import timedelta
from typing import Any

import httpx
import pytest
from sqlalchemy import func, select

from exotune.server.db.models import (
    AuditEventRow,
    AuthTokenRow,
    LoginFailureRow,
    LoginRefusalRow,
    UserRow,
)
from exotune.server.services.audit import verify_chain
from exotune.server.services.auth import PASSWORD_CHANGED, SESSION_SPENT
from exotune.server.services.security import token_digest
from exotune.server.settings import Settings

from .factories import PASSWORD, make_token, make_user
from .helpers import API, Api, acknowledging, bearer, serving
from .test_signature_limit import _world

pytestmark = pytest.mark.anyio
LIMIT = 5
NEW = "blue kettle on mars"


def _relaxed(settings: Settings, **changes: Any) -> Settings:
    """Enough in-flight requests per caller for the bursts; waits that outlast the test."""
    return settings.model_copy(
        update={
            "login_max_failures": LIMIT,
            "login_lockout_base_s": 600,
            "api_max_inflight_per_caller": 50,
            "trusted_proxies": "127.0.0.1",
        }
        | changes
    )


def _failures(api: Api, email: str) -> int:
    with api.db() as s:
        query = select(func.count()).select_from(LoginFailureRow)
        return int(s.scalar(query.where(LoginFailureRow.email == email)) or 0)


def _entries(api: Api, action: str) -> list[dict[str, Any]]:
    with api.db() as s:
        query = select(AuditEventRow.after).where(AuditEventRow.action == action)
        return [dict(e or {}) for e in s.scalars(query.order_by(AuditEventRow.id))]


def _audit_count(api: Api) -> int:
    with api.db() as s:
        return int(s.scalar(select(func.count()).select_from(AuditEventRow)) or 0)


def _let_pass(api: Api, seconds: float) -> None:
    """As if ``seconds`` had passed since every failure."""
    with api.db() as s:
        for row in s.scalars(select(LoginFailureRow)):
            row.at -= timedelta(seconds=seconds)


async def _login(
    api: Api, email: str, password: str, address: str = "198.51.100.7"
) -> httpx.Response:
    return await api.client.post(
        f"{API}/auth/token",
        data={"username": email, "password": password},
        headers={"X-Forwarded-For": address},
    )


def _signer(api: Api, headers: dict[str, str], row: dict[str, Any]) -> Callable[..., Any]:
    async def sign(password: str, address: str = "198.51.100.7") -> httpx.Response:
        return await api.client.post(
            f"{API}/threshold-sets/{row['id']}/approve",
            json={"password": password, "meaning": "approved for use"} | acknowledging(row),
            headers=headers | {"If-Match": f'"{row["version"]}"', "X-Forwarded-For": address},
        )

    return sign


def _changer(api: Api, headers: dict[str, str]) -> Callable[..., Any]:
    async def change(current: str, address: str = "198.51.100.7") -> httpx.Response:
        return await api.client.post(
            f"{API}/auth/password",
            json={"current_password": current, "new_password": NEW},
            headers=headers | {"X-Forwarded-For": address},
        )

    return change


async def _burst(n: int, attempt: Callable[[int], Awaitable[httpx.Response]]) -> list[int]:
    answers = await asyncio.gather(*(attempt(i) for i in range(n)))
    return sorted(a.status_code for a in answers)


# --- H2: the failure slot is taken before the password is checked ---------------------------


@pytest.mark.parametrize("n", [8, 16])
async def test_concurrent_wrong_logins_of_one_pair_check_at_most_the_limit(
    settings: Settings, n: int
) -> None:
    async with serving(_relaxed(settings)) as api:
        with api.db() as s:
            email = make_user(s).email
        codes = await _burst(n, lambda i: _login(api, email, f"guess {i}"))
        assert codes == [401] * LIMIT + [429] * (n - LIMIT)  # was up to n × 401
        assert _failures(api, email) == LIMIT
        assert len(_entries(api, "auth.login_failed")) == LIMIT
        # After the wait, one try (was another 8–10 at once), the rest refused.
        _let_pass(api, 601)
        codes = await _burst(n, lambda i: _login(api, email, f"again {i}"))
        assert codes == [401] + [429] * (n - 1)
        assert _failures(api, email) == LIMIT + 1
        # Refusals stay aggregated: login_failed + login_blocked + the counts is every attempt.
        blocked = len(_entries(api, "auth.login_blocked"))
        with api.db() as s:
            counted = sum(r.refused for r in s.scalars(select(LoginRefusalRow)))
            assert verify_chain(s).ok
        assert LIMIT + 1 + blocked + counted == 2 * n


async def test_a_right_password_in_a_burst_of_wrong_ones_is_no_failure(settings: Settings) -> None:
    async with serving(_relaxed(settings)) as api:
        with api.db() as s:
            email = make_user(s).email
        codes = await _burst(3, lambda i: _login(api, email, PASSWORD if i == 1 else "guess"))
        assert codes == [200, 401, 401]
        assert _failures(api, email) == 2  # the right one's slot was given back


async def test_more_concurrent_right_logins_than_the_limit_all_get_in(settings: Settings) -> None:
    """Pending slots are not failures: an attempt blocked only by them waits for them."""
    async with serving(_relaxed(settings)) as api:
        with api.db() as s:
            email = make_user(s).email
        codes = await _burst(2 * LIMIT, lambda _: _login(api, email, PASSWORD))
        assert codes == [200] * (2 * LIMIT)
        assert _failures(api, email) == 0


async def test_concurrent_wrong_current_passwords_check_at_most_the_limit(
    settings: Settings,
) -> None:
    async with serving(_relaxed(settings)) as api:
        with api.db() as s:
            user = make_user(s)
            email, sessions = user.email, [bearer(make_token(s, user)) for _ in range(8)]
        changes = [_changer(api, headers) for headers in sessions]
        codes = await _burst(8, lambda i: changes[i](f"guess {i}"))
        assert set(codes) <= {403, 429}, codes
        assert codes.count(403) <= LIMIT - 1
        assert _failures(api, email) == LIMIT  # was 8: every guess checked
        wrong = [
            e
            for e in _entries(api, "auth.password_change_refused")
            if e["reason"] == "wrong current password"
        ]
        assert len(wrong) == LIMIT


async def test_concurrent_wrong_signatures_check_at_most_the_limit(settings: Settings) -> None:
    async with serving(_relaxed(settings)) as api:
        email, headers, row = await _world(api)
        sign = _signer(api, headers, row)
        codes = await _burst(8, lambda i: sign(f"guess {i}"))
        assert set(codes) <= {401, 403, 429}, codes
        assert _failures(api, email) == LIMIT  # was 8
        wrong = [
            e
            for e in _entries(api, "threshold_set.approval_refused")
            if e["reason"] == "wrong password"
        ]
        assert len(wrong) == LIMIT
        assert _entries(api, "threshold_set.approved") == []


# --- M1: a session's own failures end it, whatever the addresses -----------------------------


async def test_a_stolen_session_rotating_addresses_ends_at_the_limit(settings: Settings) -> None:
    async with serving(_relaxed(settings, login_max_failures=3)) as api:
        email, stolen, row = await _world(api)
        change, sign = _changer(api, stolen), _signer(api, stolen, row)
        # Signatures and current passwords together, one address each: no pair reaches 3.
        assert (await change("guess 1", "203.0.113.1")).status_code == 403
        assert (await sign("guess 2", "203.0.113.2")).status_code == 403
        last = await change("guess 3", "203.0.113.3")
        assert last.status_code == 429, last.text  # was 403, and so on for 49 guesses
        assert last.json()["detail"] == SESSION_SPENT
        me = await api.client.get(f"{API}/auth/me", headers=stolen)
        assert me.status_code == 401
        # The account is not blocked: its owner logs in at their own address.
        assert (await _login(api, email, PASSWORD)).status_code == 200
        [ended] = _entries(api, "auth.session_ended")
        assert ended["reason"] == "Too many wrong passwords"
        [*_, refused] = _entries(api, "auth.password_change_refused")
        assert refused["session_ended"] is True
        with api.db() as s:
            rows = s.scalars(select(LoginFailureRow).order_by(LoginFailureRow.id)).all()
            token_id = s.scalar(select(AuthTokenRow.id).where(AuthTokenRow.revoked_at.isnot(None)))
        assert [(r.client, r.auth_token_id) for r in rows] == [
            (f"203.0.113.{i}", token_id) for i in (1, 2, 3)
        ]


# --- M2: blocked password changes and signatures do not flood the audit chain ----------------


@pytest.mark.parametrize("through", ["password", "signature"])
async def test_100_blocked_attempts_through_an_open_session_add_a_bounded_number_of_entries(
    settings: Settings, through: str
) -> None:
    spray = "203.0.113.9"
    async with serving(_relaxed(settings, login_max_failures_per_client=3)) as api:
        _, headers, row = await _world(api)
        attempt = _changer(api, headers) if through == "password" else _signer(api, headers, row)
        for i in range(3):  # the address sprays emails: it is blocked, whatever the email
            assert (
                await _login(api, f"spray-{i}@clinic.example", "a guess", spray)
            ).status_code == 401
        before = _audit_count(api)
        codes = [(await attempt(PASSWORD, spray)).status_code for _ in range(100)]
        assert codes == [429] * 100
        assert _audit_count(api) - before == 1  # was 100 chained entries
        [blocked] = _entries(api, "auth.login_blocked")
        assert (blocked["scope"], blocked["client"]) == ("client", spray)
        assert blocked["kind"] == ("password_change" if through == "password" else "signature")
        with api.db() as s:
            [pending] = s.scalars(select(LoginRefusalRow)).all()
            assert verify_chain(s).ok
        assert 1 + pending.refused == 100  # every refused attempt is told
        me = await api.client.get(f"{API}/auth/me", headers=headers)
        assert me.status_code == 200  # others' failures do not end this session


# --- M3: a login racing a password change keeps no live token --------------------------------


async def test_a_token_issued_for_the_old_password_is_refused_after_the_change(
    api: Api,
) -> None:
    with api.db() as s:
        user = make_user(s)
        owner = bearer(make_token(s, user))
    assert (await _changer(api, owner)(PASSWORD)).status_code == 200
    with api.db() as s:  # what a login that verified the old password commits after the change
        raced = make_token(s, s.get_one(UserRow, user.id))
        row = s.scalars(select(AuthTokenRow).where(AuthTokenRow.token_hash == token_digest(raced)))
        row.one().password_version = 0  # issued for the password before the change
    me = await api.client.get(f"{API}/auth/me", headers=bearer(raced))
    assert me.status_code == 401
    assert me.json()["detail"] == PASSWORD_CHANGED
    assert (await api.client.get(f"{API}/auth/me", headers=owner)).status_code == 200


async def _late_login(api: Api, email: str, i: int, address: str) -> httpx.Response:
    await asyncio.sleep(0.05 * i)  # spread over the change (the review's 0.6 s)
    return await _login(api, email, PASSWORD, address)


async def test_logins_racing_a_password_change_keep_no_live_token(settings: Settings) -> None:
    async with serving(_relaxed(settings)) as api:
        for attempt in range(3):  # a race lost once is a race
            with api.db() as s:
                user = make_user(s)
                email, owner = user.email, bearer(make_token(s, user))
            changed, *logins = await asyncio.gather(
                _changer(api, owner)(PASSWORD),
                *(_late_login(api, email, i, f"203.0.113.{attempt * 10 + i}") for i in range(8)),
            )
            assert changed.status_code == 200, changed.text
            tokens = [r.json()["access_token"] for r in logins if r.status_code == 200]
            alive = [
                (await api.client.get(f"{API}/auth/me", headers=bearer(t))).status_code
                for t in tokens
            ]
            assert 200 not in alive, f"round {attempt}: {alive}"
            assert (await api.client.get(f"{API}/auth/me", headers=owner)).status_code == 200


# --- L1: the refused change's audit entry tells the real outcome -----------------------------


async def test_a_refused_change_that_leaves_the_session_open_says_so(settings: Settings) -> None:
    address = "203.0.113.5"
    async with serving(_relaxed(settings, login_max_failures_per_client=3)) as api:
        with api.db() as s:
            headers = bearer(make_token(s, make_user(s)))
        for i in range(2):
            assert (
                await _login(api, f"other-{i}@clinic.example", "guess", address)
            ).status_code == 401
        # The third failure from the address blocks it (the client's limit), not this session.
        last = await _changer(api, headers)("not my password", address)
        assert last.status_code == 429, last.text
        assert "this session stays open" in last.json()["detail"]
        [refused] = _entries(api, "auth.password_change_refused")
        assert refused["session_ended"] is False  # was True
        assert (await api.client.get(f"{API}/auth/me", headers=headers)).status_code == 200
