"""The approve endpoint is no password oracle (issue 17, finding 2), on SQLite and PostgreSQL.

Before: 40 wrong signature passwords gave 40 × 403 and the right one 200; the login limit
never counted them, and the password was checked before If-Match and the status, so any set
id would do. Now a wrong signature password is a failed login of the signer (the same rows,
the same limit, ``login_max_failures``); the failure that reaches the limit ends the session
(429), the account's logins are blocked for the window, and every attempt is audited.
"""

from __future__ import annotations

from typing import Any

import httpx
import pytest
from sqlalchemy import func, select

from exotune.server.db.models import AuditEventRow, LoginFailureRow, UserRow
from exotune.server.settings import Settings

from .factories import PASSWORD, make_subject, make_token, make_user
from .helpers import API, Api, acknowledging, bearer, serving

pytestmark = pytest.mark.anyio
LIMIT = 3


async def _world(api: Api) -> tuple[str, dict[str, str], dict[str, Any]]:
    """A clinician's email and bearer headers, and a proposed set of a fresh subject."""
    with api.db() as s:
        user = make_user(s, role="clinician")
        email, headers = user.email, bearer(make_token(s, user))
        subject_id = make_subject(s).id
    made = await api.client.post(
        f"{API}/subjects/{subject_id}/threshold-sets",
        json={"thresholds": {"W-SD": 9.0}},
        headers=headers,
    )
    assert made.status_code == 201, made.text
    return email, headers, made.json()


async def _sign(
    api: Api,
    headers: dict[str, str],
    row: dict[str, Any],
    password: str,
    *,
    set_id: int | None = None,
    etag: str | None = None,
) -> httpx.Response:
    return await api.client.post(
        f"{API}/threshold-sets/{row['id'] if set_id is None else set_id}/approve",
        json={"password": password, "meaning": "approved for use"} | acknowledging(row),
        headers=headers | {"If-Match": etag or f'"{row["version"]}"'},
    )


def _failures(api: Api, email: str) -> int:
    with api.db() as s:
        query = select(func.count()).select_from(LoginFailureRow)
        return int(s.scalar(query.where(LoginFailureRow.email == email)) or 0)


def _entries(api: Api, action: str) -> list[dict[str, Any] | None]:
    with api.db() as s:
        query = select(AuditEventRow.after).where(AuditEventRow.action == action)
        return list(s.scalars(query.order_by(AuditEventRow.id)))


async def test_wrong_signature_passwords_end_the_session_and_throttle_the_account(
    settings: Settings,
) -> None:
    async with serving(settings.model_copy(update={"login_max_failures": LIMIT})) as api:
        email, headers, row = await _world(api)
        with api.db() as s:  # a second session of the same user, opened before the attack
            other = bearer(
                make_token(s, s.scalars(select(UserRow).where(UserRow.email == email)).one())
            )
        for attempt in range(1, LIMIT):
            wrong = await _sign(api, headers, row, f"guess {attempt}")
            assert wrong.status_code == 403, wrong.text
            assert _failures(api, email) == attempt
        last = await _sign(api, headers, row, "guess 3")
        assert last.status_code == 429, last.text
        assert int(last.headers["Retry-After"]) >= 1
        assert "this session is ended" in last.json()["detail"]
        assert _failures(api, email) == LIMIT
        # The session is over: the right password through it is refused as a login.
        again = await _sign(api, headers, row, PASSWORD)
        assert again.status_code == 401, again.text
        # Another session of the account is blocked without checking the password, and ended.
        blocked = await _sign(api, other, row, PASSWORD)
        assert blocked.status_code == 429, blocked.text
        assert (await api.client.get(f"{API}/auth/me", headers=other)).status_code == 401
        # The account is throttled: the right password does not log in.
        login = await api.client.post(
            f"{API}/auth/login", json={"email": email, "password": PASSWORD}
        )
        assert login.status_code == 429, login.text
        refused = _entries(api, "threshold_set.approval_refused")
        assert [e and e.get("failures") for e in refused[: LIMIT - 1]] == [1, 2]
        assert refused[LIMIT - 1] == {
            "reason": "wrong password",
            "client": "127.0.0.1",
            "scope": "pair",
            "session_ended": True,
        }
        assert refused[LIMIT]["reason"] == "too many wrong passwords"  # type: ignore[index]
        ended = _entries(api, "auth.session_ended")
        assert [e and e["reason"] for e in ended] == [
            "Too many wrong passwords",
            "Too many wrong passwords for this account",
        ]
        assert _entries(api, "threshold_set.approved") == []


async def test_failed_logins_and_signatures_share_one_count(settings: Settings) -> None:
    async with serving(settings.model_copy(update={"login_max_failures": LIMIT})) as api:
        email, headers, row = await _world(api)
        for _ in range(LIMIT - 1):
            failed = await api.client.post(
                f"{API}/auth/login", json={"email": email, "password": "not it"}
            )
            assert failed.status_code == 401
        last = await _sign(api, headers, row, "not it either")
        assert last.status_code == 429, last.text


async def test_if_match_and_status_are_checked_before_the_password(api: Api) -> None:
    """A wrong password on a set one may not approve says nothing and counts nothing."""
    email, headers, row = await _world(api)
    assert (await _sign(api, headers, row, "guess", set_id=999_999)).status_code == 404
    stale = await _sign(api, headers, row, "guess", etag='"7"')
    assert stale.status_code == 412, stale.text
    rejected = await api.client.post(
        f"{API}/threshold-sets/{row['id']}/reject", json={"reason": "no"}, headers=headers
    )
    assert rejected.status_code == 200
    assert (await _sign(api, headers, row, "guess")).status_code == 409
    assert _failures(api, email) == 0
    assert _entries(api, "threshold_set.approval_refused") == []


# --- Review finding F4: whose failures end a session ----------------------------------------
# Two addresses in-process: the peer 127.0.0.1 is trusted as a proxy, so X-Forwarded-For is
# the client (tests/api/test_login_lockout.py).
ATTACKER, OWNER = "203.0.113.66", "198.51.100.7"


def _from(address: str) -> dict[str, str]:
    return {"X-Forwarded-For": address}


def _trusting(settings: Settings, **changes: Any) -> Settings:
    return settings.model_copy(
        update={"login_max_failures": LIMIT, "trusted_proxies": "127.0.0.1"} | changes
    )


async def _wrong_logins(api: Api, email: str, addresses: list[str]) -> None:
    for address in addresses:
        failed = await api.client.post(
            f"{API}/auth/login",
            json={"email": email, "password": "a guess"},
            headers=_from(address),
        )
        assert failed.status_code == 401, failed.text


async def test_an_attackers_failed_logins_elsewhere_neither_block_nor_end_the_signers_session(
    settings: Settings,
) -> None:
    async with serving(_trusting(settings)) as api:
        email, headers, row = await _world(api)
        await _wrong_logins(api, email, [ATTACKER] * LIMIT)  # the attacker's address is blocked
        signed = await _sign(api, headers | _from(OWNER), row, PASSWORD)
        assert signed.status_code == 200, signed.text  # was 429, and the session ended
        me = await api.client.get(f"{API}/auth/me", headers=headers | _from(OWNER))
        assert me.status_code == 200
        assert _entries(api, "auth.session_ended") == []


async def test_an_account_blocked_everywhere_refuses_a_signature_but_keeps_the_session(
    settings: Settings,
) -> None:
    limits = _trusting(settings, login_max_failures_per_account=4)
    async with serving(limits) as api:
        email, headers, row = await _world(api)
        await _wrong_logins(api, email, [f"203.0.113.{i}" for i in range(1, 5)])
        refused = await _sign(api, headers | _from(OWNER), row, PASSWORD)
        assert refused.status_code == 429, refused.text
        assert int(refused.headers["Retry-After"]) >= 1
        assert "this session stays open" in refused.json()["detail"]
        me = await api.client.get(f"{API}/auth/me", headers=headers | _from(OWNER))
        assert me.status_code == 200  # was 401: the session had been ended
        assert _entries(api, "auth.session_ended") == []
        # A refusal that leaves the session open is a refused login (review finding M2): the
        # block's first is one auth.login_blocked entry, further ones only count.
        assert _entries(api, "threshold_set.approval_refused") == []
        [attempt] = _entries(api, "auth.login_blocked")
        assert attempt is not None
        assert attempt.pop("retry_after_s") >= 1
        assert attempt == {"client": OWNER, "kind": "signature", "scope": "account"}
        assert _failures(api, email) == 4  # the password was not checked, nothing counted


async def test_a_stolen_session_at_the_attackers_address_ends_after_its_own_failures(
    settings: Settings,
) -> None:
    async with serving(_trusting(settings)) as api:
        email, stolen, row = await _world(api)
        with api.db() as s:
            owner = bearer(
                make_token(s, s.scalars(select(UserRow).where(UserRow.email == email)).one())
            )
        for attempt in range(1, LIMIT):
            wrong = await _sign(api, stolen | _from(ATTACKER), row, f"guess {attempt}")
            assert wrong.status_code == 403, wrong.text
        last = await _sign(api, stolen | _from(ATTACKER), row, "one more guess")
        assert last.status_code == 429, last.text
        assert "this session is ended" in last.json()["detail"]
        assert (await api.client.get(f"{API}/auth/me", headers=stolen)).status_code == 401
        # The owner's own session at their own address signs (was 429, and ended too).
        signed = await _sign(api, owner | _from(OWNER), row, PASSWORD)
        assert signed.status_code == 200, signed.text
        assert [e and e["reason"] for e in _entries(api, "auth.session_ended")] == [
            "Too many wrong passwords"
        ]
