"""The hash-chained audit log: entries per action, GET /audit, `exotune audit verify`."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor

import pytest
from sqlalchemy import JSON, bindparam, delete, select, text
from typer.testing import CliRunner

from exotune.cli import app as cli
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import AuditEventRow
from exotune.server.services import audit
from exotune.server.settings import Settings

from .factories import PASSWORD, make_token, make_user
from .helpers import API, Api, bearer

pytestmark = pytest.mark.anyio


def verify(settings: Settings) -> tuple[int, str, str]:
    env = {
        "EXOTUNE_DATA_DIR": str(settings.data_dir),
        "EXOTUNE_DATABASE_URL": None if settings.is_embedded else settings.database_url,
    }
    result = CliRunner().invoke(cli, ["audit", "verify"], env=env)
    return result.exit_code, result.stdout, result.stderr


async def do_everything(api: Api) -> dict[str, str]:
    """One of each audited action; returns the secrets that must never reach the log."""
    with api.db() as s:
        admin = make_user(s, role="admin", email="admin@clinic.example")
        headers = bearer(make_token(s, admin))
    c = api.client
    user = {"email": "obs@clinic.example", "role": "observer", "password": "observer password"}
    assert (await c.post(f"{API}/users", json=user, headers=headers)).status_code == 201
    bad = {"username": "obs@clinic.example", "password": "Xq9-not-it-7Zp"}
    assert (await c.post(f"{API}/auth/token", data=bad)).status_code == 401
    good = {"username": "obs@clinic.example", "password": "observer password"}
    login = await c.post(f"{API}/auth/token", data=good)
    token = login.json()["access_token"]
    assert (await c.post(f"{API}/auth/logout", headers=bearer(token))).status_code == 204
    subject = {"code": "S-001", "exo_model": "ewalk", "height_cm": 171.5}
    created = await c.post(f"{API}/subjects", json=subject, headers=headers)
    subject_id = created.json()["id"]
    patch = {"notes": "prefers the left handrail"}
    assert (
        await c.patch(f"{API}/subjects/{subject_id}", json=patch, headers=headers)
    ).status_code == 200
    device = await c.post(
        f"{API}/devices", json={"serial": "EW-9", "exo_model": "ewalk"}, headers=headers
    )
    rotated = await c.post(f"{API}/devices/{device.json()['id']}/rotate-token", headers=headers)
    return {
        "password": "observer password",
        "wrong": "Xq9-not-it-7Zp",
        "token": token,
        "device_token": device.json()["token"],
        "rotated_token": rotated.json()["token"],
    }


async def test_every_action_is_audited_without_secrets(api: Api, settings: Settings) -> None:
    secrets = await do_everything(api)
    with api.db() as s:
        events = s.scalars(select(AuditEventRow).order_by(AuditEventRow.id)).all()
        rows = [(e.actor, e.action, e.entity_type) for e in events]
        logged = json.dumps([[e.before, e.after, e.actor] for e in events])
    assert rows == [
        ("admin@clinic.example", "user.created", "user"),
        ("obs@clinic.example", "auth.login_failed", "user"),
        ("obs@clinic.example", "auth.login", "user"),
        ("obs@clinic.example", "auth.logout", "user"),
        ("admin@clinic.example", "subject.created", "subject"),
        ("admin@clinic.example", "subject.updated", "subject"),
        ("admin@clinic.example", "device.created", "device"),
        ("admin@clinic.example", "device.token_rotated", "device"),
    ]
    for secret in secrets.values():
        assert secret not in logged
    assert "argon2" not in logged
    update = events[5]
    assert update.before is not None
    assert update.after is not None
    assert update.before["notes"] is None
    assert update.after["notes"] == "prefers the left handrail"
    assert events[0].prev_hash == audit.GENESIS_HASH
    assert all(b.prev_hash == a.hash for a, b in zip(events, events[1:], strict=False))

    code, stdout, stderr = verify(settings)
    assert code == 0, stderr
    assert "chain intact: 8 entries" in stdout


async def test_get_audit_filters_and_pages(api: Api) -> None:
    await do_everything(api)
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="admin")))
    everything = (await api.client.get(f"{API}/audit", headers=headers)).json()
    assert [e["id"] for e in everything] == sorted((e["id"] for e in everything), reverse=True)
    subject = await api.client.get(
        f"{API}/audit", params={"entity_type": "subject"}, headers=headers
    )
    assert [e["action"] for e in subject.json()] == ["subject.updated", "subject.created"]
    entity = subject.json()[0]["entity_id"]
    one = await api.client.get(
        f"{API}/audit", params={"entity_type": "subject", "entity_id": entity}, headers=headers
    )
    assert len(one.json()) == 2
    page = await api.client.get(f"{API}/audit", params={"limit": 2, "offset": 1}, headers=headers)
    assert [e["id"] for e in page.json()] == [everything[1]["id"], everything[2]["id"]]
    first = everything[-1]
    assert set(first) == {
        "id", "at", "actor", "action", "entity_type", "entity_id", "before", "after",
        "prev_hash", "hash", "subject_id", "subject_code", "trial_id", "tuning_job_id",
    }  # fmt: skip


async def test_verify_names_the_tampered_entry(api: Api, settings: Settings) -> None:
    await do_everything(api)
    with api.db() as s:
        target = s.scalars(
            select(AuditEventRow).where(AuditEventRow.action == "subject.updated")
        ).one()
        target_id = target.id
        forged = dict(target.after or {}) | {"notes": "something else"}
        statement = text("UPDATE audit_events SET after = :after WHERE id = :id").bindparams(
            bindparam("after", type_=JSON)
        )
        s.execute(statement, {"after": forged, "id": target_id})
    code, _stdout, stderr = verify(settings)
    assert code == 2
    assert f"audit chain broken at entry {target_id}" in stderr
    assert "does not match its hash" in stderr


async def test_verify_notices_a_removed_entry(api: Api, settings: Settings) -> None:
    await do_everything(api)
    with api.db() as s:
        ids = s.scalars(select(AuditEventRow.id).order_by(AuditEventRow.id)).all()
        s.execute(delete(AuditEventRow).where(AuditEventRow.id == ids[3]))
    code, _stdout, stderr = verify(settings)
    assert code == 2
    assert f"broken at entry {ids[4]}" in stderr


def test_record_refuses_secrets(settings: Settings) -> None:
    engine = make_engine(settings)
    upgrade(engine)
    with pytest.raises(ValueError, match="must not contain 'password'"):
        with transaction(session_factory(engine)) as s:
            audit.record(
                s, actor="system", action="x", entity_type="user", after={"password": PASSWORD}
            )
    with pytest.raises(ValueError, match="token_hash"):
        with transaction(session_factory(engine)) as s:
            audit.record(
                s, actor="system", action="x", entity_type="d", before={"a": [{"token_hash": 1}]}
            )
    engine.dispose()


def test_concurrent_writers_keep_one_chain(settings: Settings) -> None:
    engine = make_engine(settings)
    upgrade(engine)
    factory = session_factory(engine)

    def write(worker: int) -> None:
        for i in range(5):
            with transaction(factory) as s:
                audit.record(s, actor=f"w{worker}", action="test", entity_type="t", after={"i": i})

    with ThreadPoolExecutor(max_workers=6) as pool:
        list(pool.map(write, range(6)))
    with transaction(factory) as s:
        events = s.scalars(select(AuditEventRow).order_by(AuditEventRow.id)).all()
        report = audit.verify_chain(s)
    engine.dispose()
    assert len(events) == 30
    assert len({e.prev_hash for e in events}) == 30  # nobody chained onto the same entry
    assert report.ok
    assert report.entries == 30
