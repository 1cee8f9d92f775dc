"""What the dashboard reads: subject summaries, a subject's trials and jobs, audit verification,
the user's reaction latency, session filters, and the migration that added the latency."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

import pytest
from alembic import command
from sqlalchemy import JSON, bindparam, inspect, select, text
from sqlalchemy.orm import Session

from exotune.server.db.base import UtcDateTime, utcnow
from exotune.server.db.engine import make_engine
from exotune.server.db.migrate import alembic_config, current_revision, upgrade
from exotune.server.db.models import (
    AuditEventRow,
    BoObservationRow,
    LabelRow,
    ThresholdSetRow,
    TrialRow,
    TuningJobRow,
    UserRow,
    VisitSessionRow,
)
from exotune.server.deps import SESSION_COOKIE
from exotune.server.services.security import token_digest
from exotune.server.settings import Settings

from .factories import make_device, make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .helpers import statements as _statements
from .trialdata import trial_csv

pytestmark = pytest.mark.anyio

SUMMARY = {
    "last_session_at",
    "trial_count",
    "labelled_trial_count",
    "approved_version",
    "approved_set_id",
    "approved_accuracy",
    "proposed_count",
}


def _headers(api: Api, role: str = "observer") -> dict[str, str]:
    with api.db() as s:
        return bearer(make_token(s, make_user(s, role=role)))


def _visit(s: Session, subject_id: int, user_id: int, **values: Any) -> VisitSessionRow:
    visit = VisitSessionRow(subject_id=subject_id, created_by=user_id, **values)
    s.add(visit)
    s.flush()
    return visit


def _trial(s: Session, visit: VisitSessionRow, number: int, **values: Any) -> TrialRow:
    trial = TrialRow(session_id=visit.id, number=number, status="stopped", **values)
    s.add(trial)
    s.flush()
    return trial


def _label(s: Session, trial: TrialRow, client_id: str, *, deleted: bool = False) -> None:
    s.add(
        LabelRow(
            trial_id=trial.id,
            client_id=client_id,
            mode="walk",
            pressed_t_s=1.0,
            t_s=1.0,
            deleted_at=utcnow() if deleted else None,
        )
    )
    s.flush()


def _set(s: Session, subject_id: int, version: int, status: str, **metrics: float) -> int:
    row = ThresholdSetRow(
        subject_id=subject_id,
        version=version,
        status=status,
        document={},
        source_method="manual",
        metrics=metrics,
    )
    s.add(row)
    s.flush()
    return row.id


async def test_subjects_carry_their_summary(api: Api) -> None:
    headers = _headers(api)
    early, late = utcnow() - timedelta(days=3), utcnow() - timedelta(hours=2)
    with api.db() as s:
        user = make_user(s, role="clinician")
        rich, bare, plain = (make_subject(s, code=c) for c in ("S-A", "S-B", "S-C"))
        first = _visit(s, rich.id, user.id, started_at=early, ended_at=early)
        second = _visit(s, rich.id, user.id, started_at=late)
        labelled, only_deleted = _trial(s, first, 1), _trial(s, first, 2)
        _trial(s, second, 1)
        _label(s, labelled, "a")
        _label(s, labelled, "b", deleted=True)
        _label(s, only_deleted, "c", deleted=True)
        _set(s, rich.id, 1, "superseded", after_overall_accuracy=80.0)
        approved_id = _set(
            s, rich.id, 2, "approved", after_overall_accuracy=93.0
        )  # per cent, as the runner stores it
        _set(s, rich.id, 3, "proposed")
        _set(s, rich.id, 4, "proposed")
        _set(s, rich.id, 5, "rejected")
        plain_set_id = _set(s, plain.id, 1, "approved")  # manual: no accuracy in its metrics
        ids = {"rich": rich.id, "bare": bare.id, "plain": plain.id}

    listed = await api.client.get(f"{API}/subjects", headers=headers)
    assert listed.status_code == 200, listed.text
    rows = {row["code"]: row for row in listed.json()}
    assert {k: rows["S-A"][k] for k in SUMMARY - {"last_session_at"}} == {
        "trial_count": 3,
        "labelled_trial_count": 1,
        "approved_version": 2,
        "approved_set_id": approved_id,
        "approved_accuracy": 0.93,
        "proposed_count": 2,
    }
    assert rows["S-A"]["last_session_at"].startswith(late.strftime("%Y-%m-%dT%H:%M:%S"))
    assert {k: rows["S-B"][k] for k in SUMMARY} == {
        "last_session_at": None,
        "trial_count": 0,
        "labelled_trial_count": 0,
        "approved_version": None,
        "approved_set_id": None,
        "approved_accuracy": None,
        "proposed_count": 0,
    }
    assert (rows["S-C"]["approved_set_id"], rows["S-C"]["approved_accuracy"]) == (
        plain_set_id,
        None,
    )
    for name, subject_id in ids.items():
        one = await api.client.get(f"{API}/subjects/{subject_id}", headers=headers)
        assert one.status_code == 200, name
        assert one.json() == next(r for r in listed.json() if r["id"] == subject_id)

    clinician = _headers(api, "clinician")
    created = await api.client.post(
        f"{API}/subjects", json={"code": "S-NEW", "exo_model": "ewalk"}, headers=clinician
    )
    assert created.status_code == 201
    assert created.json()["trial_count"] == 0
    assert SUMMARY <= set(created.json())
    patched = await api.client.patch(
        f"{API}/subjects/{ids['rich']}", json={"notes": "n"}, headers=clinician
    )
    assert patched.status_code == 200
    assert (patched.json()["notes"], patched.json()["trial_count"]) == ("n", 3)


async def test_the_subject_list_costs_the_same_queries_for_more_subjects(api: Api) -> None:
    headers = _headers(api)

    def add(n: int, prefix: str) -> None:
        with api.db() as s:
            user = make_user(s)
            for i in range(n):
                subject = make_subject(s, code=f"{prefix}-{i}")
                trial = _trial(s, _visit(s, subject.id, user.id), 1)
                _label(s, trial, "x")
                _set(s, subject.id, 1, "approved", after_overall_accuracy=0.9)
                _set(s, subject.id, 2, "proposed")

    add(2, "Q")
    with _statements(api) as few:
        assert (await api.client.get(f"{API}/subjects", headers=headers)).status_code == 200
    add(6, "R")
    with _statements(api) as many:
        response = await api.client.get(f"{API}/subjects", headers=headers)
    assert len(response.json()) == 8
    assert len(many) == len(few)


async def test_a_subjects_trials_oldest_first_with_counts(api: Api) -> None:
    headers = _headers(api)
    with api.db() as s:
        subject, other = make_subject(s, code="SIM-T"), make_subject(s)
        device, device_token = make_device(s)
        user = make_user(s)
        streamed = _visit(s, subject.id, user.id, device_id=device.id).id
        imported = _visit(s, subject.id, user.id).id
        _trial(s, _visit(s, other.id, user.id), 1)  # another subject's
    started = await api.client.post(f"{API}/sessions/{streamed}/trials", headers=headers)
    recording_id = started.json()["id"]
    for seq in (0, 1):
        chunk = {
            "t0": seq * 0.05,
            "sample_rate_hz": 100,
            "thigh_angle_deg": [1.0] * 5,
            "grf": [0.0] * 5,
        }
        put = await api.client.put(
            f"{API}/device/trials/{recording_id}/chunks/{seq}",
            json=chunk,
            headers=bearer(device_token),
        )
        assert put.status_code == 201, put.text
    upload = {"file": ("t.csv", trial_csv("SIM-T", n=400).encode())}
    done = await api.client.post(
        f"{API}/sessions/{imported}/trials/import", files=upload, headers=headers
    )
    assert done.status_code == 201, done.text
    imported_trial = done.json()["trials"][0]
    imported_id, imported_labels = imported_trial["id"], imported_trial["label_count"]
    assert imported_labels >= 1
    labels = await api.client.get(f"{API}/trials/{imported_id}/labels", headers=headers)
    gone = labels.json()[0]["id"]
    assert (await api.client.delete(f"{API}/labels/{gone}", headers=headers)).status_code == 204

    listed = await api.client.get(f"{API}/subjects/{subject.id}/trials", headers=headers)
    assert listed.status_code == 200, listed.text
    rows = listed.json()
    assert [r["id"] for r in rows] == [recording_id, imported_id]
    assert set(rows[0]) == {
        "id", "session_id", "number", "status", "name", "sample_rate_hz", "started_at",
        "stopped_at", "sample_count", "label_count",
    }  # fmt: skip
    assert {k: rows[0][k] for k in ("session_id", "number", "status", "sample_count")} == {
        "session_id": streamed,
        "number": 1,
        "status": "recording",
        "sample_count": 10,
    }
    assert (rows[0]["label_count"], rows[0]["sample_rate_hz"], rows[0]["stopped_at"]) == (
        0,
        100.0,
        None,
    )
    assert (rows[1]["status"], rows[1]["name"], rows[1]["sample_count"]) == ("imported", None, 400)
    assert rows[1]["label_count"] == imported_labels - 1

    missing = await api.client.get(f"{API}/subjects/999999/trials", headers=headers)
    assert missing.status_code == 404
    assert missing.json()["detail"] == "There is no subject with id 999999."
    assert (await api.client.get(f"{API}/subjects/{subject.id}/trials")).status_code == 401


async def test_a_subjects_tuning_jobs_newest_first_without_trace(api: Api) -> None:
    headers = _headers(api)
    now = utcnow()
    with api.db() as s:
        subject, other = make_subject(s), make_subject(s)
        user = make_user(s)
        trial = _trial(s, _visit(s, subject.id, user.id), 1, label_revision=2)
        revisions = {"old": {str(trial.id): 1}, "current": {str(trial.id): 2}}
        jobs = [
            TuningJobRow(
                subject_id=subject.id,
                method="bo",
                pair="W-S",
                status="succeeded",
                created_at=now - timedelta(minutes=30 - i),
                label_revisions=revisions["old" if i == 0 else "current"],
            )
            for i in range(3)
        ]
        s.add_all([*jobs, TuningJobRow(subject_id=other.id, method="sba", pair="W-S")])
        s.flush()
        s.add(BoObservationRow(job_id=jobs[2].id, iteration=1, x=[1.0, 2.0], y=0.3, source="bo"))
        ids = [job.id for job in jobs]

    listed = await api.client.get(f"{API}/subjects/{subject.id}/tuning-jobs", headers=headers)
    assert listed.status_code == 200, listed.text
    rows = listed.json()
    assert [r["id"] for r in rows] == ids[::-1]
    assert all(r["trace"] == [] for r in rows)
    assert [r["stale"] for r in rows] == [False, False, True]
    single = await api.client.get(f"{API}/tuning-jobs/{ids[2]}", headers=headers)
    assert set(rows[0]) == set(single.json())
    assert len(single.json()["trace"]) == 1  # the job itself still shows its trace
    assert rows[0] == single.json() | {"trace": []}

    page = await api.client.get(
        f"{API}/subjects/{subject.id}/tuning-jobs",
        params={"limit": 1, "offset": 1},
        headers=headers,
    )
    assert [r["id"] for r in page.json()] == [ids[1]]
    missing = await api.client.get(f"{API}/subjects/999999/tuning-jobs", headers=headers)
    assert missing.status_code == 404
    bad = await api.client.get(
        f"{API}/subjects/{subject.id}/tuning-jobs", params={"limit": 0}, headers=headers
    )
    assert bad.status_code == 422


async def test_audit_verify_is_for_admins_and_sees_tampering(api: Api) -> None:
    admin = _headers(api, "admin")
    subject = await api.client.post(
        f"{API}/subjects", json={"code": "S-V", "exo_model": "ewalk"}, headers=admin
    )
    await api.client.patch(
        f"{API}/subjects/{subject.json()['id']}", json={"notes": "x"}, headers=admin
    )
    with api.db() as s:
        events = s.scalars(select(AuditEventRow).order_by(AuditEventRow.id)).all()
        first_id, head = events[0].id, events[-1].hash
        count = len(events)

    intact = await api.client.get(f"{API}/audit/verify", headers=admin)
    assert intact.status_code == 200, intact.text
    assert intact.json() == {
        "ok": True,
        "entries": count,
        "detail": f"chain intact: {count} entries",
        "broken_id": None,
        "head_hash": head,
    }
    for role in ("observer", "clinician"):
        refused = await api.client.get(f"{API}/audit/verify", headers=_headers(api, role))
        assert refused.status_code == 403, role
    assert (await api.client.get(f"{API}/audit/verify")).status_code == 401

    with api.db() as s:
        statement = text("UPDATE audit_events SET after = :after WHERE id = :id").bindparams(
            bindparam("after", type_=JSON)
        )
        s.execute(statement, {"after": {"code": "S-FORGED"}, "id": first_id})
    broken = (await api.client.get(f"{API}/audit/verify", headers=admin)).json()
    assert broken["ok"] is False
    assert (broken["entries"], broken["broken_id"]) == (0, first_id)
    assert broken["detail"].startswith(f"audit chain broken at entry {first_id}:")
    assert "does not match its hash" in broken["detail"]


async def test_each_user_sets_their_own_reaction_latency(api: Api) -> None:
    with api.db() as s:
        observer, other = make_user(s, role="observer"), make_user(s, role="clinician")
        headers, other_headers = bearer(make_token(s, observer)), bearer(make_token(s, other))
        cookie = make_token(s, observer, kind="cookie")
    me = await api.client.get(f"{API}/auth/me", headers=headers)
    assert me.json()["reaction_latency_s"] == 0.25

    changed = await api.client.patch(
        f"{API}/auth/me", json={"reaction_latency_s": 0.4}, headers=headers
    )
    assert changed.status_code == 200, changed.text
    assert changed.json() == me.json() | {"reaction_latency_s": 0.4}
    assert (await api.client.get(f"{API}/auth/me", headers=headers)).json()[
        "reaction_latency_s"
    ] == 0.4
    assert (await api.client.get(f"{API}/auth/me", headers=other_headers)).json()[
        "reaction_latency_s"
    ] == 0.25
    again = await api.client.patch(
        f"{API}/auth/me", json={"reaction_latency_s": 0.4}, headers=headers
    )
    assert again.status_code == 200
    with api.db() as s:
        entries = s.scalars(
            select(AuditEventRow).where(AuditEventRow.action == "user.settings_updated")
        ).all()
        assert [(e.actor, e.entity_id, e.before, e.after) for e in entries] == [
            (
                observer.email,
                str(observer.id),
                {"reaction_latency_s": 0.25},
                {"reaction_latency_s": 0.4},
            )
        ]  # the repeat changed nothing and is not audited

    for body in (
        {"reaction_latency_s": 2.5},
        {"reaction_latency_s": -0.1},
        {},
        {"reaction_latency_s": 0.3, "role": "admin"},
    ):
        refused = await api.client.patch(f"{API}/auth/me", json=body, headers=headers)
        assert refused.status_code == 422, body
    for edge in (0, 2):
        ok = await api.client.patch(
            f"{API}/auth/me", json={"reaction_latency_s": edge}, headers=headers
        )
        assert (ok.status_code, ok.json()["reaction_latency_s"], ok.json()["role"]) == (
            200,
            edge,
            "observer",
        )
    assert (
        await api.client.patch(f"{API}/auth/me", json={"reaction_latency_s": 1})
    ).status_code == 401

    api.client.cookies.set(SESSION_COOKIE, cookie)
    no_csrf = await api.client.patch(f"{API}/auth/me", json={"reaction_latency_s": 0.3})
    assert no_csrf.status_code == 403
    browser = await api.client.patch(
        f"{API}/auth/me",
        json={"reaction_latency_s": 0.3},
        headers={"X-CSRF-Token": "csrf-" + cookie},
    )
    assert browser.status_code == 200, browser.text
    assert browser.json()["reaction_latency_s"] == 0.3
    api.client.cookies.clear()
    with api.db() as s:
        assert s.get_one(UserRow, observer.id).reaction_latency_s == 0.3
    users = await api.client.get(f"{API}/users", headers=_headers(api, "admin"))
    assert {u["id"]: u["reaction_latency_s"] for u in users.json()}[observer.id] == 0.3


async def test_sessions_filter_by_device_and_open(api: Api) -> None:
    headers = _headers(api)
    now = utcnow()
    with api.db() as s:
        user = make_user(s)
        a, b = make_subject(s).id, make_subject(s).id
        d1, d2 = make_device(s)[0].id, make_device(s)[0].id

        def visit(subject: int, device: int | None, minutes: int, *, ended: bool) -> int:
            at = now - timedelta(minutes=minutes)
            values = {"device_id": device, "started_at": at, "ended_at": at if ended else None}
            return _visit(s, subject, user.id, **values).id

        s1 = visit(a, d1, 40, ended=True)
        s2 = visit(a, d1, 30, ended=False)
        s3 = visit(b, d2, 20, ended=False)
        s4 = visit(b, None, 10, ended=True)

    async def ids(**params: Any) -> list[int]:
        response = await api.client.get(f"{API}/sessions", params=params, headers=headers)
        assert response.status_code == 200, response.text
        return [row["id"] for row in response.json()]

    assert await ids() == [s4, s3, s2, s1]
    assert await ids(device_id=d1) == [s2, s1]
    assert await ids(device_id=d1, open="true") == [s2]
    assert await ids(device_id=d2, open="false") == []
    assert await ids(open="true") == [s3, s2]
    assert await ids(open="false") == [s4, s1]
    assert await ids(subject_id=b, open="true") == [s3]
    missing = await api.client.get(f"{API}/sessions", params={"device_id": 999999}, headers=headers)
    assert missing.status_code == 404
    assert missing.json()["detail"] == "There is no device with id 999999."
    bad = await api.client.get(f"{API}/sessions", params={"open": "maybe"}, headers=headers)
    assert bad.status_code == 422


def _downgrade(engine: Any, revision: str) -> None:
    cfg = alembic_config()
    with engine.begin() as connection:
        cfg.attributes["connection"] = connection
        command.downgrade(cfg, revision)


def _latency_column(engine: Any) -> dict[str, Any] | None:
    columns = {c["name"]: c for c in inspect(engine).get_columns("users")}
    return columns.get("reaction_latency_s")  # type: ignore[return-value]


def test_migration_0002_adds_and_removes_the_latency_column(settings: Settings) -> None:
    engine = make_engine(settings)
    try:
        upgrade(engine, "0001")
        now = utcnow()
        at = bindparam("at", type_=UtcDateTime())
        with engine.begin() as conn:  # rows written by a 0001 server, referencing the user
            conn.execute(
                text(
                    "INSERT INTO users (email, password_hash, role, active, created_at) "
                    "VALUES ('old@clinic.example', 'x', 'admin', :active, :at)"
                ).bindparams(at),
                {"active": True, "at": now},
            )
            user_id = conn.scalar(text("SELECT id FROM users"))
            conn.execute(
                text(
                    "INSERT INTO auth_tokens (user_id, token_hash, kind, created_at, expires_at) "
                    "VALUES (:user_id, :digest, 'bearer', :at, :at)"
                ).bindparams(at),
                {"user_id": user_id, "digest": token_digest("t"), "at": now},
            )
            conn.execute(
                text(
                    "INSERT INTO subjects (code, exo_model, created_at) "
                    "VALUES ('S-1', 'ewalk', :at)"
                ).bindparams(at),
                {"at": now},
            )
            conn.execute(
                text(
                    "INSERT INTO sessions (subject_id, created_by, started_at) "
                    "VALUES ((SELECT id FROM subjects), :user_id, :at)"
                ).bindparams(at),
                {"user_id": user_id, "at": now},
            )
        assert _latency_column(engine) is None

        upgrade(engine, "0002")
        assert current_revision(engine) == "0002"
        column = _latency_column(engine)
        assert column is not None
        assert column["nullable"] is False
        with engine.connect() as conn:
            assert conn.scalar(text("SELECT reaction_latency_s FROM users")) == 0.25

        _downgrade(engine, "0001")
        assert current_revision(engine) == "0001"
        assert _latency_column(engine) is None
        with engine.connect() as conn:  # nothing that references users was touched
            for table in ("users", "auth_tokens", "sessions"):
                assert conn.scalar(text(f"SELECT count(*) FROM {table}")) == 1, table

        upgrade(engine, "0002")
        assert current_revision(engine) == "0002"
    finally:
        engine.dispose()
