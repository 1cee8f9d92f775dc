"""Users over the API (admin) and `exotune users create` (password from stdin)."""

from __future__ import annotations

import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from exotune.cli import app as cli
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import AuditEventRow, AuthTokenRow, UserRow
from exotune.server.services.security import verify_password
from exotune.server.settings import Settings

from .factories import PASSWORD, count_rows, make_token, make_user
from .helpers import API, Api, bearer

pytestmark = pytest.mark.anyio


async def admin_headers(api: Api) -> dict[str, str]:
    with api.db() as s:
        return bearer(make_token(s, make_user(s, role="admin")))


async def test_admin_creates_and_lists_users(api: Api) -> None:
    headers = await admin_headers(api)
    body = {
        "email": " New.Person@Clinic.example ",
        "role": "observer",
        "password": "a long password",
    }
    created = await api.client.post(f"{API}/users", json=body, headers=headers)
    assert created.status_code == 201
    user = created.json()
    assert set(user) == {
        "id",
        "email",
        "role",
        "active",
        "created_at",
        "reaction_latency_s",
        "password_changed_at",
        "must_change_password",
    }
    assert user["email"] == "new.person@clinic.example"
    listed = await api.client.get(f"{API}/users", headers=headers)
    assert listed.status_code == 200
    assert [u["email"] for u in listed.json()][-1] == "new.person@clinic.example"
    assert "hash" not in listed.text
    assert "argon2" not in listed.text
    with api.db() as s:
        row = s.get(UserRow, user["id"])
        assert row is not None
        assert row.password_hash.startswith("$argon2id$")
        assert verify_password(row.password_hash, "a long password")
        event = s.scalars(select(AuditEventRow).where(AuditEventRow.action == "user.created")).one()
        assert event.after == {
            "email": "new.person@clinic.example",
            "role": "observer",
            "active": True,
        }


@pytest.mark.parametrize(
    ("body", "status", "phrase"),
    [
        ({"email": "x@clinic.example", "role": "observer", "password": "short"}, 422, "10 char"),
        (
            {"email": "not-an-email", "role": "observer", "password": "a long password"},
            422,
            "email",
        ),
        *(  # issue 17 low finding: markup, spaces, no domain (the first was accepted before)
            ({"email": bad, "role": "observer", "password": "a long password"}, 422, "email")
            for bad in ("<img/src=x/onerror=alert(1)>@x.y", "a b@clinic.example", "a@b", "a@-x.y")
        ),
        ({"email": "x@clinic.example", "role": "boss", "password": "a long password"}, 422, "role"),
        ({"email": "x@clinic.example", "role": "observer"}, 422, "'password' is required"),
    ],
)
async def test_bad_users_are_refused(
    api: Api, body: dict[str, str], status: int, phrase: str
) -> None:
    headers = await admin_headers(api)
    with api.db() as s:
        before = count_rows(s, UserRow, AuditEventRow)
    response = await api.client.post(f"{API}/users", json=body, headers=headers)
    assert response.status_code == status
    assert phrase in response.json()["detail"]
    with api.db() as s:
        assert count_rows(s, UserRow, AuditEventRow) == before


async def test_duplicate_email_is_a_conflict(api: Api) -> None:
    headers = await admin_headers(api)
    body = {"email": "twice@clinic.example", "role": "clinician", "password": "a long password"}
    assert (await api.client.post(f"{API}/users", json=body, headers=headers)).status_code == 201
    again = await api.client.post(
        f"{API}/users", json=body | {"email": "TWICE@clinic.example"}, headers=headers
    )
    assert again.status_code == 409
    assert again.json() == {"detail": "A user with the email twice@clinic.example already exists."}


async def test_admin_reads_one_user(api: Api) -> None:
    headers = await admin_headers(api)
    with api.db() as s:
        user = make_user(s, role="clinician", email="one@clinic.example")
    shown = await api.client.get(f"{API}/users/{user.id}", headers=headers)
    assert shown.status_code == 200
    assert shown.json() | {"created_at": None, "password_changed_at": None} == {
        "id": user.id,
        "email": "one@clinic.example",
        "role": "clinician",
        "active": True,
        "created_at": None,
        "reaction_latency_s": 0.25,
        "password_changed_at": None,
        "must_change_password": False,
    }
    missing = await api.client.get(f"{API}/users/99999", headers=headers)
    assert missing.status_code == 404
    assert missing.json() == {"detail": "There is no user with id 99999."}


def _user_events(api: Api, user_id: int) -> list[AuditEventRow]:
    with api.db() as s:
        return list(
            s.scalars(
                select(AuditEventRow)
                .where(
                    AuditEventRow.action == "user.updated", AuditEventRow.entity_id == str(user_id)
                )
                .order_by(AuditEventRow.id)
            )
        )


async def test_admin_changes_the_role_and_it_is_audited(api: Api) -> None:
    headers = await admin_headers(api)
    with api.db() as s:
        user = make_user(s, role="observer", email="obs@clinic.example")
        own = bearer(make_token(s, user))
    url = f"{API}/users/{user.id}"
    changed = await api.client.patch(url, json={"role": "clinician"}, headers=headers)
    assert changed.status_code == 200, changed.text
    assert (changed.json()["role"], changed.json()["active"]) == ("clinician", True)
    [event] = _user_events(api, user.id)
    assert event.before == {"email": "obs@clinic.example", "role": "observer", "active": True}
    assert event.after == {"email": "obs@clinic.example", "role": "clinician", "active": True}
    me = await api.client.get(f"{API}/auth/me", headers=own)  # a role change keeps sessions
    assert me.json()["role"] == "clinician"

    with api.db() as s:
        before = count_rows(s, UserRow, AuditEventRow)
    same = await api.client.patch(url, json={"role": "clinician", "active": True}, headers=headers)
    assert same.status_code == 200
    nothing = await api.client.patch(url, json={}, headers=headers)
    assert nothing.status_code == 200
    with api.db() as s:
        assert count_rows(s, UserRow, AuditEventRow) == before  # no change, no audit entry
    missing = await api.client.patch(f"{API}/users/99999", json={"role": "admin"}, headers=headers)
    assert missing.status_code == 404
    assert missing.json() == {"detail": "There is no user with id 99999."}


@pytest.mark.parametrize(
    ("body", "problem"),
    [
        ({"password": "a new long password"}, "'password' is not a known field"),
        ({"role": "admin", "email": "boss@clinic.example"}, "'email' is not a known field"),
        ({"password_hash": "$argon2id$x"}, "'password_hash' is not a known field"),
        ({"active": None}, "active cannot be null"),
        ({"role": "root"}, "'role': input should be 'observer', 'clinician' or 'admin'"),
    ],
)
async def test_only_role_and_active_can_change(
    api: Api, body: dict[str, object], problem: str
) -> None:
    headers = await admin_headers(api)
    with api.db() as s:
        user = make_user(s, role="observer", email="fixed@clinic.example")
        password_hash = user.password_hash
        before = count_rows(s, UserRow, AuditEventRow)
    response = await api.client.patch(f"{API}/users/{user.id}", json=body, headers=headers)
    assert response.status_code == 422
    assert response.json() == {"detail": f"Invalid request: {problem}."}
    with api.db() as s:
        assert count_rows(s, UserRow, AuditEventRow) == before
        row = s.get_one(UserRow, user.id)
        assert (row.email, row.role, row.active) == ("fixed@clinic.example", "observer", True)
        assert row.password_hash == password_hash


async def test_deactivating_ends_every_session_of_the_user(api: Api) -> None:
    headers = await admin_headers(api)
    with api.db() as s:
        user = make_user(s, role="clinician", email="leaver@clinic.example")
        tokens = [make_token(s, user), make_token(s, user, kind="cookie")]
    login = await api.client.post(
        f"{API}/auth/token", data={"username": "leaver@clinic.example", "password": PASSWORD}
    )
    token = login.json()["access_token"]
    assert (await api.client.get(f"{API}/auth/me", headers=bearer(token))).status_code == 200

    off = await api.client.patch(f"{API}/users/{user.id}", json={"active": False}, headers=headers)
    assert off.status_code == 200, off.text
    assert off.json()["active"] is False
    after = await api.client.get(f"{API}/auth/me", headers=bearer(token))
    assert after.status_code == 401
    assert after.json() == {"detail": "This account is deactivated; ask an administrator."}
    cookie = await api.client.get(
        f"{API}/auth/me", headers={"Cookie": f"exotune_session={tokens[1]}"}
    )
    assert cookie.status_code == 401
    with api.db() as s:
        rows = s.scalars(select(AuthTokenRow).where(AuthTokenRow.user_id == user.id)).all()
        assert len(rows) == 3
        assert all(row.revoked_at is not None for row in rows)
    [event] = _user_events(api, user.id)
    assert (event.before["active"], event.after["active"]) == (True, False)
    again = await api.client.post(
        f"{API}/auth/token", data={"username": "leaver@clinic.example", "password": PASSWORD}
    )
    assert again.status_code == 401
    assert again.json() == {"detail": "Incorrect email or password."}

    # Reactivated, the account logs in anew; the revoked tokens stay revoked.
    on = await api.client.patch(f"{API}/users/{user.id}", json={"active": True}, headers=headers)
    assert on.status_code == 200
    old = await api.client.get(f"{API}/auth/me", headers=bearer(tokens[0]))
    assert old.status_code == 401
    assert old.json() == {"detail": "This session was logged out; log in again."}
    fresh = await api.client.post(
        f"{API}/auth/token", data={"username": "leaver@clinic.example", "password": PASSWORD}
    )
    assert fresh.status_code == 200


async def test_the_last_active_admin_cannot_demote_or_deactivate_themselves(api: Api) -> None:
    with api.db() as s:
        admin = make_user(s, role="admin", email="root@clinic.example")
        headers = bearer(make_token(s, admin))
        make_user(s, role="admin", email="retired@clinic.example", active=False)
        before = count_rows(s, UserRow, AuthTokenRow, AuditEventRow)
    url = f"{API}/users/{admin.id}"
    for body, change in [
        ({"active": False}, "deactivated"),
        ({"role": "clinician"}, "made clinician"),
        ({"role": "observer", "active": False}, "deactivated"),
    ]:
        response = await api.client.patch(url, json=body, headers=headers)
        assert response.status_code == 409, body
        assert response.json() == {
            "detail": f"root@clinic.example is the last active admin and cannot be {change}; "
            "make another user an admin first."
        }
    with api.db() as s:
        assert count_rows(s, UserRow, AuthTokenRow, AuditEventRow) == before
        row = s.get_one(UserRow, admin.id)
        assert (row.role, row.active) == ("admin", True)
    assert (await api.client.get(f"{API}/auth/me", headers=headers)).status_code == 200

    # With a second active admin, the first may step down; the second is then the last.
    with api.db() as s:
        other = make_user(s, role="observer", email="next@clinic.example")
        other_headers = bearer(make_token(s, other))
    promoted = await api.client.patch(
        f"{API}/users/{other.id}", json={"role": "admin"}, headers=headers
    )
    assert promoted.status_code == 200
    stepped_down = await api.client.patch(url, json={"role": "clinician"}, headers=headers)
    assert stepped_down.status_code == 200, stepped_down.text
    assert (await api.client.get(url, headers=headers)).status_code == 403  # no longer admin
    last = await api.client.patch(
        f"{API}/users/{other.id}", json={"active": False}, headers=other_headers
    )
    assert last.status_code == 409
    assert "next@clinic.example is the last active admin" in last.json()["detail"]


async def test_an_admin_who_deactivates_themselves_is_logged_out(api: Api) -> None:
    with api.db() as s:
        make_user(s, role="admin")
        admin = make_user(s, role="admin", email="going@clinic.example")
        headers = bearer(make_token(s, admin))
    response = await api.client.patch(
        f"{API}/users/{admin.id}", json={"active": False}, headers=headers
    )
    assert response.status_code == 200
    assert response.json()["active"] is False
    after = await api.client.get(f"{API}/auth/me", headers=headers)
    assert after.status_code == 401


def _env(settings: Settings) -> dict[str, str | None]:
    return {
        "EXOTUNE_DATA_DIR": str(settings.data_dir),
        "EXOTUNE_DATABASE_URL": None if settings.is_embedded else settings.database_url,
    }


def _migrated(settings: Settings) -> None:
    if not settings.is_embedded:  # the embedded database is upgraded by the command itself
        engine = make_engine(settings)
        upgrade(engine)
        engine.dispose()


def test_cli_creates_a_user_from_stdin(settings: Settings) -> None:
    _migrated(settings)
    runner = CliRunner()
    result = runner.invoke(
        cli,
        ["users", "create", "--email", "Admin@Clinic.example", "--role", "admin"],
        input="a long password\nignored second line\n",
        env=_env(settings),
    )
    assert result.exit_code == 0, result.stderr
    assert "created admin admin@clinic.example" in result.stdout
    assert "a long password" not in result.stdout + result.stderr
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        user = s.scalars(select(UserRow)).one()
        assert user.role == "admin"
        assert verify_password(user.password_hash, "a long password")
        event = s.scalars(select(AuditEventRow)).one()
        assert (event.actor, event.action) == ("system", "user.created")
    engine.dispose()

    duplicate = runner.invoke(
        cli,
        ["users", "create", "--email", "admin@clinic.example", "--role", "clinician"],
        input="another long password\n",
        env=_env(settings),
    )
    assert duplicate.exit_code == 2
    assert "already exists" in duplicate.stderr


@pytest.mark.parametrize(
    ("args", "password", "phrase"),
    [
        (["--email", "a@clinic.example", "--role", "admin"], "short\n", "at least 10 characters"),
        (["--email", "a@clinic.example", "--role", "admin"], "", "no password on stdin"),
        (["--email", "a@clinic.example", "--role", "chief"], "a long password\n", "role"),
        (["--email", "nope", "--role", "admin"], "a long password\n", "not an email"),
    ],
)
def test_cli_refuses_bad_users(
    settings: Settings, args: list[str], password: str, phrase: str
) -> None:
    _migrated(settings)
    result = CliRunner().invoke(cli, ["users", "create", *args], input=password, env=_env(settings))
    assert result.exit_code == 2
    assert result.stderr.startswith("error:")
    assert phrase in result.stderr
