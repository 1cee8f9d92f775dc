"""Passwords (issue 17, low finding): strength, change, admin reset, expiry; SQLite and PostgreSQL.

Before: any 10 characters were a password (``aaaaaaaaaa``), and a password could be neither
changed, nor reset by an administrator, nor expire. Now a new password must not be guessable
(NIST SP 800-63B: length, no composition rules, no common or patterned passwords, nothing of
the account's email name); ``POST /auth/password`` changes one's own (ending the other
sessions; a wrong current password is a failed login); ``POST /users/{id}/password`` (and
``exotune users reset-password``) sets a temporary one that must be changed at the next login;
``EXOTUNE_PASSWORD_MAX_AGE_DAYS`` makes old passwords due.
"""

from __future__ import annotations

from datetime import timedelta

import pytest
from sqlalchemy import func, select
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect
from typer.testing import CliRunner

from exotune.cli import app as cli
from exotune.server.app import create_app
from exotune.server.db.base import utcnow
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import AuditEventRow, AuthTokenRow, LoginFailureRow, UserRow
from exotune.server.services.security import verify_password
from exotune.server.settings import Settings

from .factories import (
    PASSWORD,
    count_rows,
    make_device,
    make_recording_trial,
    make_token,
    make_user,
)
from .helpers import API, Api, bearer, serving

pytestmark = pytest.mark.anyio
NEW = "blue kettle on mars"
LIMIT = 3


async def _admin(api: Api) -> dict[str, str]:
    with api.db() as s:
        return bearer(make_token(s, make_user(s, role="admin")))


def _events(api: Api, action: str) -> list[AuditEventRow]:
    with api.db() as s:
        query = select(AuditEventRow).where(AuditEventRow.action == action)
        return list(s.scalars(query.order_by(AuditEventRow.id)))


def _live_tokens(api: Api, user_id: int) -> int:
    with api.db() as s:
        return int(
            s.scalar(
                select(func.count())
                .select_from(AuthTokenRow)
                .where(AuthTokenRow.user_id == user_id, AuthTokenRow.revoked_at.is_(None))
            )
            or 0
        )


# --- strength -------------------------------------------------------------------------------

GUESSABLE = [
    ("aaaaaaaaaa", "repeats"),  # the example: accepted before
    ("abcabcabcabc", "repeats"),
    ("abcdefghij", "sequences"),
    ("1234567890", "common password"),
    ("qwertyuiop", "common password"),
    ("asdfghjkl;", "rows of keys"),
    ("password123", "common password"),
    ("Password1!", "commonly used password"),
    ("letmein12345", "commonly used password"),
]


@pytest.mark.parametrize(("password", "why"), GUESSABLE)
async def test_guessable_passwords_are_refused_with_advice(
    api: Api, password: str, why: str
) -> None:
    headers = await _admin(api)
    with api.db() as s:
        before = count_rows(s, UserRow, AuditEventRow)
    body = {"email": "new@clinic.example", "role": "observer", "password": password}
    response = await api.client.post(f"{API}/users", json=body, headers=headers)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert detail.startswith("This password is too easy to guess")
    assert why in detail.lower()
    assert "choose a longer passphrase" in detail
    with api.db() as s:
        assert count_rows(s, UserRow, AuditEventRow) == before


@pytest.mark.parametrize(
    "password", ["ana.lopez walks far", "walk-AnaLopez-2029!", "my lopez family tree"]
)
async def test_a_password_with_the_email_name_is_refused(api: Api, password: str) -> None:
    headers = await _admin(api)
    body = {"email": "Ana.Lopez@clinic.example", "role": "observer", "password": password}
    response = await api.client.post(f"{API}/users", json=body, headers=headers)
    assert response.status_code == 422, response.text
    assert "contains the account's email name" in response.json()["detail"]
    assert "choose a longer passphrase" in response.json()["detail"]


async def test_short_passwords_are_told_to_be_longer(api: Api) -> None:
    headers = await _admin(api)
    body = {"email": "new@clinic.example", "role": "observer", "password": "Xq9-7Zp!"}
    response = await api.client.post(f"{API}/users", json=body, headers=headers)
    assert response.status_code == 422
    assert response.json()["detail"] == (
        "The password must be at least 10 characters long: choose a longer passphrase "
        "instead, e.g. three or four unrelated words (no digits or symbols are needed)."
    )


@pytest.mark.parametrize("password", [PASSWORD, NEW, "Xq9-not-it-7Zp", "gait lab on tuesday"])
async def test_passphrases_are_accepted(api: Api, password: str) -> None:
    headers = await _admin(api)
    body = {"email": "new@clinic.example", "role": "observer", "password": password}
    response = await api.client.post(f"{API}/users", json=body, headers=headers)
    assert response.status_code == 201, response.text
    assert response.json()["must_change_password"] is False


# --- change ---------------------------------------------------------------------------------


async def _cookie_login(api: Api, email: str, password: str) -> str:
    """Log in with the client's cookie jar; returns the CSRF token."""
    login = await api.client.post(f"{API}/auth/login", json={"email": email, "password": password})
    assert login.status_code == 200, login.text
    return str(login.json()["csrf_token"])


async def test_changing_the_password_ends_the_other_sessions_only(api: Api) -> None:
    with api.db() as s:
        user = make_user(s, role="clinician", email="cli@clinic.example")
        others = [bearer(make_token(s, user)), bearer(make_token(s, user, kind="cookie"))]
    csrf = await _cookie_login(api, "cli@clinic.example", PASSWORD)
    body = {"current_password": PASSWORD, "new_password": NEW}
    no_csrf = await api.client.post(f"{API}/auth/password", json=body)
    assert no_csrf.status_code == 403  # a cookie write needs its CSRF token, as every other
    assert "X-CSRF-Token" in no_csrf.json()["detail"]

    changed = await api.client.post(
        f"{API}/auth/password", json=body, headers={"X-CSRF-Token": csrf}
    )
    assert changed.status_code == 200, changed.text
    assert changed.json()["must_change_password"] is False
    for headers in others:  # someone who knew the old password is logged out
        assert (await api.client.get(f"{API}/auth/me", headers=headers)).status_code == 401
    assert (await api.client.get(f"{API}/subjects")).status_code == 200  # this session goes on
    assert _live_tokens(api, user.id) == 1
    old = await api.client.post(
        f"{API}/auth/token", data={"username": "cli@clinic.example", "password": PASSWORD}
    )
    assert old.status_code == 401
    new = await api.client.post(
        f"{API}/auth/token", data={"username": "cli@clinic.example", "password": NEW}
    )
    assert new.status_code == 200
    [event] = _events(api, "auth.password_changed")
    assert (event.actor, event.entity_id) == ("cli@clinic.example", str(user.id))
    assert event.after is not None
    assert event.after["other_sessions_ended"] == 2
    assert event.after["kind"] == "cookie"
    assert PASSWORD not in str(event.after)
    assert NEW not in str(event.after)
    with api.db() as s:
        row = s.get_one(UserRow, user.id)
        assert verify_password(row.password_hash, NEW)
        assert row.password_changed_at is not None
        assert row.password_changed_at > row.created_at


@pytest.mark.parametrize(
    ("new_password", "phrase"),
    [
        (PASSWORD, "The new password is the current one"),
        ("aaaaaaaaaa", "too easy to guess"),
        ("short", "at least 10 characters"),
    ],
)
async def test_a_refused_new_password_changes_nothing(
    api: Api, new_password: str, phrase: str
) -> None:
    with api.db() as s:
        user = make_user(s)
        headers, other = bearer(make_token(s, user)), bearer(make_token(s, user))
    body = {"current_password": PASSWORD, "new_password": new_password}
    response = await api.client.post(f"{API}/auth/password", json=body, headers=headers)
    assert response.status_code == 422, response.text
    assert phrase in response.json()["detail"]
    assert (await api.client.get(f"{API}/auth/me", headers=other)).status_code == 200
    assert _events(api, "auth.password_changed") == []
    with api.db() as s:
        assert verify_password(s.get_one(UserRow, user.id).password_hash, PASSWORD)


async def test_wrong_current_passwords_are_failed_logins(settings: Settings) -> None:
    async with serving(settings.model_copy(update={"login_max_failures": LIMIT})) as api:
        with api.db() as s:
            user = make_user(s, email="guess@clinic.example")
            headers, other = bearer(make_token(s, user)), bearer(make_token(s, user))
        body = {"current_password": "not my password", "new_password": NEW}
        for _ in range(LIMIT - 1):
            wrong = await api.client.post(f"{API}/auth/password", json=body, headers=headers)
            assert wrong.status_code == 403
            assert wrong.json()["detail"] == (
                "The current password is not correct: enter the password you logged in with."
            )
        last = await api.client.post(f"{API}/auth/password", json=body, headers=headers)
        assert last.status_code == 429
        assert "this session is ended" in last.json()["detail"]
        assert int(last.headers["retry-after"]) > 0
        assert (await api.client.get(f"{API}/auth/me", headers=headers)).status_code == 401
        right = body | {"current_password": PASSWORD}  # blocked: not even checked
        blocked = await api.client.post(f"{API}/auth/password", json=right, headers=other)
        assert blocked.status_code == 429
        login = await api.client.post(
            f"{API}/auth/token", data={"username": "guess@clinic.example", "password": PASSWORD}
        )
        assert login.status_code == 429  # the account's logins are blocked for the window
        with api.db() as s:
            failures = s.scalar(
                select(func.count())
                .select_from(LoginFailureRow)
                .where(LoginFailureRow.email == "guess@clinic.example")
            )
            assert failures == LIMIT
            assert verify_password(s.get_one(UserRow, user.id).password_hash, PASSWORD)
        refused = [e.after or {} for e in _events(api, "auth.password_change_refused")]
        assert [r.get("failures") for r in refused] == [1, 2, None, None]
        assert refused[LIMIT - 1]["session_ended"] is True
        assert refused[LIMIT]["reason"] == "too many wrong passwords"


# --- reset by an admin ----------------------------------------------------------------------


async def test_an_admin_reset_ends_the_sessions_and_forces_a_change(api: Api) -> None:
    admin = await _admin(api)
    with api.db() as s:
        user = make_user(s, role="clinician", email="forgot@clinic.example")
        old_session = bearer(make_token(s, user))
    reset = await api.client.post(
        f"{API}/users/{user.id}/password", json={"password": "temporary gait lab"}, headers=admin
    )
    assert reset.status_code == 200, reset.text
    assert reset.json()["must_change_password"] is True
    assert (await api.client.get(f"{API}/auth/me", headers=old_session)).status_code == 401
    [event] = _events(api, "user.password_reset")
    assert event.entity_id == str(user.id)
    assert event.after == {
        "email": "forgot@clinic.example",
        "must_change_password": True,
        "sessions_ended": 1,
    }

    token = await api.client.post(
        f"{API}/auth/token",
        data={"username": "forgot@clinic.example", "password": "temporary gait lab"},
    )
    assert token.status_code == 200
    assert token.json()["must_change_password"] is True
    headers = bearer(token.json()["access_token"])
    refused = await api.client.get(f"{API}/subjects", headers=headers)
    assert refused.status_code == 403
    assert refused.json()["detail"].startswith(
        "An administrator set a temporary password for this account: change your password"
    )
    write = await api.client.post(
        f"{API}/subjects", json={"code": "S-PW-1", "exo_model": "ewalk"}, headers=headers
    )
    assert write.status_code == 403
    me = await api.client.get(f"{API}/auth/me", headers=headers)
    assert me.status_code == 200
    assert me.json()["must_change_password"] is True

    body = {"current_password": "temporary gait lab", "new_password": NEW}
    changed = await api.client.post(f"{API}/auth/password", json=body, headers=headers)
    assert changed.status_code == 200, changed.text
    assert changed.json()["must_change_password"] is False
    assert (await api.client.get(f"{API}/subjects", headers=headers)).status_code == 200
    [changed_event] = _events(api, "auth.password_changed")
    assert changed_event.after is not None
    assert changed_event.after["was_due"].startswith("An administrator set a temporary")


async def test_a_must_change_session_can_still_log_out(api: Api) -> None:
    admin = await _admin(api)
    with api.db() as s:
        user = make_user(s)
    reset = await api.client.post(
        f"{API}/users/{user.id}/password", json={"password": "temporary gait lab"}, headers=admin
    )
    assert reset.status_code == 200
    csrf = await _cookie_login(api, user.email, "temporary gait lab")
    me = await api.client.get(f"{API}/auth/me")
    assert me.json()["must_change_password"] is True
    out = await api.client.post(f"{API}/auth/logout", headers={"X-CSRF-Token": csrf})
    assert out.status_code == 204


@pytest.mark.parametrize(
    ("who", "password", "status", "phrase"),
    [
        ("clinician", "temporary gait lab", 403, "needs the admin role"),
        ("self", "temporary gait lab", 403, "cannot reset your own password"),
        ("admin", "aaaaaaaaaa", 422, "too easy to guess"),
        ("nobody", "temporary gait lab", 404, "no user with id"),
    ],
)
async def test_refused_resets_change_nothing(
    api: Api, who: str, password: str, status: int, phrase: str
) -> None:
    with api.db() as s:
        admin = make_user(s, role="admin")
        target = admin if who == "self" else make_user(s)
        caller = make_user(s, role="clinician") if who == "clinician" else admin
        headers, target_session = bearer(make_token(s, caller)), bearer(make_token(s, target))
        target_id = 99999 if who == "nobody" else target.id
    response = await api.client.post(
        f"{API}/users/{target_id}/password", json={"password": password}, headers=headers
    )
    assert response.status_code == status, response.text
    assert phrase in response.json()["detail"]
    assert (await api.client.get(f"{API}/auth/me", headers=target_session)).status_code == 200
    assert _events(api, "user.password_reset") == []
    with api.db() as s:
        row = s.get_one(UserRow, target.id)
        assert verify_password(row.password_hash, PASSWORD)
        assert row.must_change_password is False


def _env(settings: Settings) -> dict[str, str | None]:
    return {
        "EXOTUNE_DATA_DIR": str(settings.data_dir),
        "EXOTUNE_DATABASE_URL": None if settings.is_embedded else settings.database_url,
    }


def test_cli_resets_a_password_from_stdin_or_generated(settings: Settings) -> None:
    engine = make_engine(settings)
    upgrade(engine)
    with transaction(session_factory(engine)) as s:
        user = make_user(s, role="clinician", email="cli-reset@clinic.example")
        make_token(s, user)
    runner = CliRunner()
    args = ["users", "reset-password", "--email", "CLI-Reset@clinic.example"]
    weak = runner.invoke(cli, args, input="aaaaaaaaaa\n", env=_env(settings))
    assert weak.exit_code == 2
    assert "too easy to guess" in weak.stderr
    typed = runner.invoke(cli, args, input="temporary gait lab\n", env=_env(settings))
    assert typed.exit_code == 0, typed.stderr
    assert "1 session(s) ended" in typed.stdout
    assert "temporary gait lab" not in typed.stdout + typed.stderr
    generated = runner.invoke(cli, [*args, "--generate"], env=_env(settings))
    assert generated.exit_code == 0, generated.stderr
    password = generated.stdout.split("temporary password: ")[1].strip()
    missing = runner.invoke(
        cli, ["users", "reset-password", "--email", "nobody@clinic.example", "--generate"],
        env=_env(settings),
    )  # fmt: skip
    assert missing.exit_code == 2
    assert "there is no user with the email nobody@clinic.example" in missing.stderr
    with transaction(session_factory(engine)) as s:
        row = s.get_one(UserRow, user.id)
        assert row.must_change_password is True
        assert verify_password(row.password_hash, password)
        live = select(AuthTokenRow).where(AuthTokenRow.revoked_at.is_(None))
        assert s.scalars(live).all() == []
        events = s.scalars(
            select(AuditEventRow.actor).where(AuditEventRow.action == "user.password_reset")
        ).all()
        assert events == ["system", "system"]
    engine.dispose()


# --- expiry ---------------------------------------------------------------------------------


async def test_expiry_is_off_by_default(api: Api) -> None:
    with api.db() as s:
        user = make_user(s)
        user.password_changed_at = utcnow() - timedelta(days=3650)
        headers = bearer(make_token(s, user))
    assert (await api.client.get(f"{API}/subjects", headers=headers)).status_code == 200
    me = await api.client.get(f"{API}/auth/me", headers=headers)
    assert me.json()["must_change_password"] is False


async def test_a_password_older_than_the_max_age_must_be_changed(settings: Settings) -> None:
    async with serving(settings.model_copy(update={"password_max_age_days": 90})) as api:
        with api.db() as s:
            old = make_user(s, email="old@clinic.example")
            old.password_changed_at = utcnow() - timedelta(days=91)
            recent = make_user(s)
            recent.password_changed_at = utcnow() - timedelta(days=89)
            recent_headers = bearer(make_token(s, recent))
        assert (await api.client.get(f"{API}/subjects", headers=recent_headers)).status_code == 200
        login = await api.client.post(
            f"{API}/auth/login", json={"email": "old@clinic.example", "password": PASSWORD}
        )
        assert login.status_code == 200
        assert login.json()["user"]["must_change_password"] is True
        csrf = {"X-CSRF-Token": login.json()["csrf_token"]}
        refused = await api.client.get(f"{API}/subjects")
        assert refused.status_code == 403
        assert refused.json()["detail"].startswith(
            "This account's password is older than 90 days: change your password"
        )
        body = {"current_password": PASSWORD, "new_password": NEW}
        changed = await api.client.post(f"{API}/auth/password", json=body, headers=csrf)
        assert changed.status_code == 200, changed.text
        assert changed.json()["must_change_password"] is False
        assert (await api.client.get(f"{API}/subjects")).status_code == 200


def test_the_live_socket_is_closed_while_the_password_must_be_changed(settings: Settings) -> None:
    with TestClient(create_app(settings, migrate=True)) as client:
        with transaction(client.app.state.sessions) as s:  # type: ignore[attr-defined]
            user = make_user(s)
            device, _token = make_device(s)
            trial_id = make_recording_trial(s, device=device, user=user).id
            user.must_change_password = True  # as an admin's reset leaves it
            headers = {"Origin": "http://testserver"} | bearer(make_token(s, user))
        with pytest.raises(WebSocketDisconnect) as raised:
            with client.websocket_connect(f"{API}/trials/{trial_id}/live", headers=headers) as ws:
                ws.receive_json()
        assert raised.value.code == 4403
        assert raised.value.reason.startswith("An administrator set a temporary password")
