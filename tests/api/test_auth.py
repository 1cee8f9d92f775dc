"""Login, bearer tokens, cookie sessions with CSRF, logout, expiry, rate limiting."""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import select, update

from exotune.server.db.base import utcnow
from exotune.server.db.models import AuditEventRow, AuthTokenRow, LoginFailureRow
from exotune.server.settings import Settings

from .factories import PASSWORD, count_rows, make_device, make_token, make_user
from .helpers import API, Api, bearer, serving

pytestmark = pytest.mark.anyio


async def token_for(api: Api, email: str, password: str = PASSWORD) -> str:
    response = await api.client.post(
        f"{API}/auth/token", data={"username": email, "password": password}
    )
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["token_type"] == "bearer"
    return str(body["access_token"])


async def test_token_me_logout(api: Api) -> None:
    with api.db() as s:
        user = make_user(s, role="clinician", email="Ana@Clinic.example")
    response = await api.client.post(
        f"{API}/auth/token", data={"username": "ana@clinic.example", "password": PASSWORD}
    )
    assert response.status_code == 200
    body = response.json()
    assert set(body) == {"access_token", "token_type", "expires_in", "must_change_password"}
    assert body["expires_in"] == 24 * 3600
    assert body["must_change_password"] is False
    token = body["access_token"]
    me = await api.client.get(f"{API}/auth/me", headers=bearer(token))
    assert me.status_code == 200
    assert me.json() == {
        "id": user.id,
        "email": "ana@clinic.example",
        "role": "clinician",
        "active": True,
        "created_at": me.json()["created_at"],
        "reaction_latency_s": 0.25,
        "password_changed_at": me.json()["password_changed_at"],
        "must_change_password": False,
        "exploration_trials": False,  # the server's setting (off by default)
    }
    with api.db() as s:  # only the digest is stored
        stored = s.scalars(select(AuthTokenRow.token_hash)).all()
        assert token not in stored
        assert len(stored) == 1
        assert len(stored[0]) == 64
    assert (await api.client.post(f"{API}/auth/logout", headers=bearer(token))).status_code == 204
    after = await api.client.get(f"{API}/auth/me", headers=bearer(token))
    assert after.status_code == 401
    assert "logged out" in after.json()["detail"]
    assert after.headers["www-authenticate"] == "Bearer"


async def test_anonymous_is_told_how_to_log_in(api: Api) -> None:
    response = await api.client.get(f"{API}/auth/me")
    assert response.status_code == 401
    assert "/api/v1/auth/token" in response.json()["detail"]
    garbage = await api.client.get(f"{API}/auth/me", headers=bearer("not-a-token"))
    assert garbage.status_code == 401


async def test_cookie_session_needs_csrf_on_writes(api: Api) -> None:
    with api.db() as s:
        make_user(s, role="clinician", email="c@clinic.example")
    login = await api.client.post(
        f"{API}/auth/login", json={"email": "c@clinic.example", "password": PASSWORD}
    )
    assert login.status_code == 200
    body = login.json()
    assert body["user"]["email"] == "c@clinic.example"
    assert "password_hash" not in body["user"]
    csrf = body["csrf_token"]
    cookies = login.headers.get_list("set-cookie")
    session_cookie = next(c for c in cookies if c.startswith("exotune_session="))
    assert "HttpOnly" in session_cookie
    assert "SameSite=strict" in session_cookie
    assert "Secure" not in session_cookie  # plain http here; https sets it
    assert "Path=/api/v1" in session_cookie
    assert any(c.startswith(f"exotune_csrf={csrf}") for c in cookies)

    assert (await api.client.get(f"{API}/auth/me")).status_code == 200  # reads need no CSRF
    subject = {"code": "S-CSRF", "exo_model": "ewalk"}
    with api.db() as s:
        before = count_rows(s, AuditEventRow)
    denied = await api.client.post(f"{API}/subjects", json=subject)
    assert denied.status_code == 403
    assert "X-CSRF-Token" in denied.json()["detail"]
    wrong = await api.client.post(
        f"{API}/subjects", json=subject, headers={"X-CSRF-Token": "guess"}
    )
    assert wrong.status_code == 403
    with api.db() as s:
        assert count_rows(s, AuditEventRow) == before
    ok = await api.client.post(f"{API}/subjects", json=subject, headers={"X-CSRF-Token": csrf})
    assert ok.status_code == 201

    # A cookie session is not a bearer token, and logout needs the CSRF header too.
    raw = api.client.cookies["exotune_session"]
    assert (await api.client.get(f"{API}/auth/me", headers=bearer(raw))).status_code == 401
    assert (await api.client.post(f"{API}/auth/logout")).status_code == 403
    out = await api.client.post(f"{API}/auth/logout", headers={"X-CSRF-Token": csrf})
    assert out.status_code == 204
    assert "exotune_session" not in api.client.cookies  # logout deletes the cookies
    replay = await api.client.get(f"{API}/auth/me", headers={"Cookie": f"exotune_session={raw}"})
    assert replay.status_code == 401


async def test_secure_cookie_over_https(settings: Settings) -> None:
    async with serving(settings) as api:
        with api.db() as s:
            make_user(s, email="https@clinic.example")
        api.client.base_url = "https://test"
        login = await api.client.post(
            f"{API}/auth/login", json={"email": "https@clinic.example", "password": PASSWORD}
        )
    assert login.status_code == 200
    assert all("Secure" in c for c in login.headers.get_list("set-cookie"))


async def test_expired_token_is_refused(api: Api) -> None:
    with api.db() as s:
        user = make_user(s)
        token = make_token(s, user)
    assert (await api.client.get(f"{API}/auth/me", headers=bearer(token))).status_code == 200
    with api.db() as s:
        s.execute(update(AuthTokenRow).values(expires_at=utcnow() - timedelta(seconds=1)))
    response = await api.client.get(f"{API}/auth/me", headers=bearer(token))
    assert response.status_code == 401
    assert "expired" in response.json()["detail"]


async def test_inactive_user_cannot_log_in_or_use_old_tokens(api: Api) -> None:
    with api.db() as s:
        user = make_user(s, email="gone@clinic.example", active=False)
        token = make_token(s, user)
    response = await api.client.post(
        f"{API}/auth/token", data={"username": "gone@clinic.example", "password": PASSWORD}
    )
    assert response.status_code == 401
    assert response.json() == {"detail": "Incorrect email or password."}
    assert (await api.client.get(f"{API}/auth/me", headers=bearer(token))).status_code == 401


async def test_unknown_email_and_wrong_password_look_the_same(api: Api) -> None:
    with api.db() as s:
        make_user(s, email="known@clinic.example")
    wrong_password = await api.client.post(
        f"{API}/auth/login", json={"email": "known@clinic.example", "password": "not the one"}
    )
    unknown_email = await api.client.post(
        f"{API}/auth/login", json={"email": "nobody@clinic.example", "password": PASSWORD}
    )
    assert wrong_password.status_code == unknown_email.status_code == 401
    assert (
        wrong_password.json() == unknown_email.json() == {"detail": "Incorrect email or password."}
    )
    with api.db() as s:  # both are recorded and audited, without the password
        assert count_rows(s, LoginFailureRow)["login_failures"] == 2
        events = s.scalars(
            select(AuditEventRow).where(AuditEventRow.action == "auth.login_failed")
        ).all()
        assert [e.actor for e in events] == ["known@clinic.example", "nobody@clinic.example"]
        assert [e.after["reason"] for e in events] == ["wrong password", "unknown email"]
        assert all("not the one" not in str(e.after) for e in events)


async def test_failed_logins_are_rate_limited_per_email(api: Api) -> None:
    with api.db() as s:
        make_user(s, email="target@clinic.example")
    form = {"username": "target@clinic.example", "password": "guess-guess"}
    for _ in range(5):
        assert (await api.client.post(f"{API}/auth/token", data=form)).status_code == 401
    blocked = await api.client.post(f"{API}/auth/token", data=form)
    assert blocked.status_code == 429
    retry_after = int(blocked.headers["retry-after"])
    assert 1 <= retry_after <= 15 * 60
    assert "Too many failed logins" in blocked.json()["detail"]
    # The right password does not get through while blocked (no guessing during the block).
    right = {"username": "target@clinic.example", "password": PASSWORD}
    assert (await api.client.post(f"{API}/auth/token", data=right)).status_code == 429
    # Another account from the same client is not blocked (the per-client limit is higher).
    with api.db() as s:
        make_user(s, email="other@clinic.example")
    await token_for(api, "other@clinic.example")
    # When the window has passed, the user gets in; the failures stay as the trail.
    with api.db() as s:
        s.execute(update(LoginFailureRow).values(at=utcnow() - timedelta(minutes=16)))
    await token_for(api, "target@clinic.example")
    with api.db() as s:
        assert count_rows(s, LoginFailureRow)["login_failures"] == 5
        actions = s.scalars(select(AuditEventRow.action).order_by(AuditEventRow.id)).all()
        assert actions.count("auth.login_failed") == 5
        # The block's first refusal is an entry; the second is counted in the block's entry,
        # written at the pair's next login (issue 17, finding 8).
        assert actions.count("auth.login_blocked") == 1
        counted = s.scalars(
            select(AuditEventRow.after).where(AuditEventRow.action == "auth.logins_refused")
        ).all()
        assert [e["refused"] for e in counted] == [1]
        assert actions[-2:] == ["auth.logins_refused", "auth.login"]


async def test_success_resets_the_email_count_but_keeps_the_rows(api: Api) -> None:
    with api.db() as s:
        make_user(s, email="typo@clinic.example")
    form = {"username": "typo@clinic.example", "password": "typo-typo-typo"}
    for _ in range(4):
        assert (await api.client.post(f"{API}/auth/token", data=form)).status_code == 401
    await token_for(api, "typo@clinic.example")
    for _ in range(4):  # four more mistakes after a success are still allowed
        assert (await api.client.post(f"{API}/auth/token", data=form)).status_code == 401
    with api.db() as s:
        assert count_rows(s, LoginFailureRow)["login_failures"] == 8


async def test_failed_logins_are_rate_limited_per_client(settings: Settings) -> None:
    limited = settings.model_copy(update={"login_max_failures_per_client": 3})
    async with serving(limited) as api:
        for i in range(3):
            form = {"username": f"spray{i}@clinic.example", "password": "guess-guess"}
            assert (await api.client.post(f"{API}/auth/token", data=form)).status_code == 401
        form = {"username": "fresh@clinic.example", "password": "guess-guess"}
        blocked = await api.client.post(f"{API}/auth/token", data=form)
    assert blocked.status_code == 429
    assert int(blocked.headers["retry-after"]) > 0


async def test_device_and_user_tokens_do_not_cross(api: Api) -> None:
    with api.db() as s:
        _, device_token = make_device(s)
    response = await api.client.get(f"{API}/auth/me", headers=bearer(device_token))
    assert response.status_code == 401
