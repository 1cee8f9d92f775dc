"""Users over the API (admin) and `exotune users create` (password from stdin)."""

from __future__ import annotations

import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from exotune.cli import app as cli
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import AuditEvent, User
from exotune.server.services.security import verify_password
from exotune.server.settings import Settings

from .factories import count_rows, make_token, make_user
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
    assert set(user) == {"id", "email", "role", "active", "created_at"}
    assert user["email"] == "new.person@clinic.example"
    listed = await api.client.get(f"{API}/users", headers=headers)
    assert listed.status_code == 200
    assert [u["email"] for u in listed.json()][-1] == "new.person@clinic.example"
    assert "hash" not in listed.text
    assert "argon2" not in listed.text
    with api.db() as s:
        row = s.get(User, user["id"])
        assert row is not None
        assert row.password_hash.startswith("$argon2id$")
        assert verify_password(row.password_hash, "a long password")
        event = s.scalars(select(AuditEvent).where(AuditEvent.action == "user.created")).one()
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
        ({"email": "x@clinic.example", "role": "boss", "password": "a long password"}, 422, "role"),
        ({"email": "x@clinic.example", "role": "observer"}, 422, "'password' is required"),
    ],
)
async def test_bad_users_are_refused(
    api: Api, body: dict[str, str], status: int, phrase: str
) -> None:
    headers = await admin_headers(api)
    with api.db() as s:
        before = count_rows(s, User, AuditEvent)
    response = await api.client.post(f"{API}/users", json=body, headers=headers)
    assert response.status_code == status
    assert phrase in response.json()["detail"]
    with api.db() as s:
        assert count_rows(s, User, AuditEvent) == before


async def test_duplicate_email_is_a_conflict(api: Api) -> None:
    headers = await admin_headers(api)
    body = {"email": "twice@clinic.example", "role": "clinician", "password": "a long password"}
    assert (await api.client.post(f"{API}/users", json=body, headers=headers)).status_code == 201
    again = await api.client.post(
        f"{API}/users", json=body | {"email": "TWICE@clinic.example"}, headers=headers
    )
    assert again.status_code == 409
    assert again.json() == {"detail": "A user with the email twice@clinic.example already exists."}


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
        user = s.scalars(select(User)).one()
        assert user.role == "admin"
        assert verify_password(user.password_hash, "a long password")
        event = s.scalars(select(AuditEvent)).one()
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
