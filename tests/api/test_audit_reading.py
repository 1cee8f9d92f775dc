"""Reading the audit log: the subject of each entry, the actions, a date range, the export."""

from __future__ import annotations

import csv
import hashlib
import io
import json
from datetime import timedelta
from typing import Any

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from exotune.server.db.models import (
    AuditEventRow,
    LabelRow,
    ThresholdSetRow,
    TrialRow,
    TuningJobRow,
    UserRow,
    VisitSessionRow,
)
from exotune.server.services import audit

from .factories import make_device, make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .helpers import statements as _statements

pytestmark = pytest.mark.anyio

HASHED = ("at", "actor", "action", "entity_type", "entity_id", "before", "after")


def _admin(api: Api) -> dict[str, str]:
    with api.db() as s:
        return bearer(make_token(s, make_user(s, role="admin")))


def _note(s: Session, action: str, entity_type: str, entity_id: int | str | None) -> int:
    return audit.record(
        s, actor="ana@clinic.example", action=action, entity_type=entity_type, entity_id=entity_id
    ).id


def _world(s: Session, user: UserRow) -> dict[str, int]:
    """A subject with a session, trial, label, tuning job and the set it proposed; a device."""
    subject = make_subject(s, code="S-017")
    visit = VisitSessionRow(subject_id=subject.id, created_by=user.id)
    s.add(visit)
    s.flush()
    trial = TrialRow(session_id=visit.id, number=1, status="stopped")
    s.add(trial)
    s.flush()
    label = LabelRow(trial_id=trial.id, client_id="k1", mode="walk", pressed_t_s=1.0, t_s=1.0)
    job = TuningJobRow(subject_id=subject.id, method="bo", pair="W-S")
    s.add_all([label, job])
    s.flush()
    proposed = ThresholdSetRow(
        subject_id=subject.id,
        version=1,
        status="proposed",
        document={},
        source_method="bo",
        metrics={},
        tuning_job_id=job.id,
    )
    manual = ThresholdSetRow(
        subject_id=subject.id, version=2, status="proposed", document={}, source_method="manual"
    )
    s.add_all([proposed, manual])
    s.flush()
    device, _token = make_device(s)
    return {
        "subject": subject.id,
        "session": visit.id,
        "trial": trial.id,
        "label": label.id,
        "tuning_job": job.id,
        "threshold_set": proposed.id,
        "manual_set": manual.id,
        "device": device.id,
        "user": user.id,
    }


async def test_each_entry_carries_its_subject_and_page(api: Api) -> None:
    headers = _admin(api)
    with api.db() as s:
        ids = _world(s, make_user(s, role="clinician"))
        for kind in ("subject", "session", "trial", "label", "tuning_job", "threshold_set"):
            _note(s, f"{kind}.touched", kind, ids[kind])
        _note(s, "threshold_set.touched", "threshold_set", ids["manual_set"])
        _note(s, "device.created", "device", ids["device"])
        _note(s, "user.created", "user", ids["user"])
        _note(s, "label.updated", "label", 999_999)  # a row that does not exist
    listed = (await api.client.get(f"{API}/audit", headers=headers)).json()
    context = {
        (e["entity_type"], e["entity_id"]): (
            e["subject_code"], e["subject_id"], e["trial_id"], e["tuning_job_id"]
        )
        for e in listed
    }  # fmt: skip
    subject, trial, job = ids["subject"], ids["trial"], ids["tuning_job"]
    assert context == {
        ("subject", str(subject)): ("S-017", subject, None, None),
        ("session", str(ids["session"])): ("S-017", subject, None, None),
        ("trial", str(trial)): ("S-017", subject, trial, None),
        ("label", str(ids["label"])): ("S-017", subject, trial, None),
        ("tuning_job", str(job)): ("S-017", subject, None, job),
        ("threshold_set", str(ids["threshold_set"])): ("S-017", subject, None, job),
        ("threshold_set", str(ids["manual_set"])): ("S-017", subject, None, None),
        ("device", str(ids["device"])): (None, None, None, None),
        ("user", str(ids["user"])): (None, None, None, None),
        ("label", "999999"): (None, None, None, None),
    }


async def test_subjects_of_a_page_take_one_query_whatever_its_length(api: Api) -> None:
    headers = _admin(api)
    with api.db() as s:
        ids = _world(s, make_user(s, role="clinician"))
    queries: list[list[str]] = []
    for n in (1, 30):
        with api.db() as s:
            for _ in range(n):
                for kind in ("trial", "label", "threshold_set", "tuning_job", "subject"):
                    _note(s, f"{kind}.touched", kind, ids[kind])
        with _statements(api) as seen:
            page = await api.client.get(f"{API}/audit", params={"limit": 5 * n}, headers=headers)
        assert {e["subject_code"] for e in page.json()} == {"S-017"}
        # Only the page's own statements: the app's background loops query the engine too.
        queries.append([q for q in seen if "audit_events" in q or "subjects" in q])
    assert len(queries[0]) == len(queries[1]) == 2  # the page, then every subject on it


async def test_actions_lists_what_the_log_holds(api: Api) -> None:
    headers = _admin(api)
    with api.db() as s:
        for action in ("auth.login", "auth.login", "threshold_set.approved", "auth.login_failed"):
            _note(s, action, "user", 1)
    found = (await api.client.get(f"{API}/audit/actions", headers=headers)).json()
    assert found == [
        {"action": "auth.login", "entries": 2, "login": True},
        {"action": "auth.login_failed", "entries": 1, "login": False},
        {"action": "threshold_set.approved", "entries": 1, "login": False},
    ]


async def test_routine_logins_can_be_left_out(api: Api) -> None:
    headers = _admin(api)
    with api.db() as s:
        for action in ("auth.login", "auth.logout", "auth.session_ended", "auth.login_failed"):
            _note(s, action, "user", 1)
        _note(s, "threshold_set.approved", "threshold_set", 1)
    everything = (await api.client.get(f"{API}/audit", headers=headers)).json()
    assert len(everything) == 5
    shown = await api.client.get(
        f"{API}/audit", params={"include_logins": "false"}, headers=headers
    )
    assert [e["action"] for e in shown.json()] == ["threshold_set.approved", "auth.login_failed"]
    one = await api.client.get(f"{API}/audit", params={"action": "auth.login"}, headers=headers)
    assert [e["action"] for e in one.json()] == ["auth.login"]  # the old filter, unchanged


async def test_a_date_range_bounds_the_list(api: Api) -> None:
    headers = _admin(api)
    with api.db() as s:
        first, second, third = (_note(s, f"x.n{i}", "user", i) for i in range(3))
        at = {e.id: e.at for e in s.scalars(select(AuditEventRow))}
        # Spread them over three days, so that dates and datetimes both bound them.
        for offset, entry in enumerate((first, second, third)):
            s.get_one(AuditEventRow, entry).at = at[third] - timedelta(days=2 - offset)
    day = {entry: (at[third] - timedelta(days=2 - i)).date() for i, entry in enumerate(
        (first, second, third))}  # fmt: skip

    async def ids(**params: str) -> list[int]:
        got = await api.client.get(f"{API}/audit", params=params, headers=headers)
        assert got.status_code == 200, got.text
        return [e["id"] for e in got.json()]

    assert await ids(**{"from": day[second].isoformat()}) == [third, second]
    assert await ids(to=day[second].isoformat()) == [second, first]  # through that day
    assert await ids(**{"from": day[second].isoformat(), "to": day[second].isoformat()}) == [second]
    moment = (at[third] - timedelta(days=1)).isoformat()  # `second` at that instant
    assert await ids(**{"from": moment}) == [third, second]  # at or after
    assert await ids(to=moment) == [first]  # before
    naive = (at[third] - timedelta(days=1)).replace(tzinfo=None).isoformat()
    assert await ids(to=naive) == [first]  # a time without a zone is UTC
    zulu = (at[third] - timedelta(days=1)).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    assert await ids(**{"from": zulu}) == [third, second]


@pytest.mark.parametrize(
    ("params", "says"),
    [
        ({"from": "2026-12-15", "to": "2026-12-14"}, "'from' (2026-12-15) must be before 'to'"),
        ({"from": "2026-12-14T10:00:00Z", "to": "2026-12-14T10:00:00Z"}, "holds no time"),
        ({"from": "yesterday"}, "'from' must be an ISO date"),
        ({"to": "2026-13-01"}, "'to' must be an ISO date"),
    ],
)
@pytest.mark.parametrize("path", ["", "/export.jsonl", "/export.csv"])
async def test_a_bad_date_range_is_refused(
    api: Api, params: dict[str, str], says: str, path: str
) -> None:
    refused = await api.client.get(f"{API}/audit{path}", params=params, headers=_admin(api))
    assert refused.status_code == 422
    assert says in refused.json()["detail"]


def _verify_offline(lines: list[dict[str, Any]]) -> None:
    """What an auditor does with the export: recompute each hash, follow the links."""
    for entry in lines:
        hashed = {key: entry[key] for key in HASHED}
        text = json.dumps(hashed, sort_keys=True, separators=(",", ":"), ensure_ascii=False)
        assert hashlib.sha256((entry["prev_hash"] + text).encode()).hexdigest() == entry["hash"]
    for earlier, later in zip(lines, lines[1:], strict=False):
        assert later["prev_hash"] == earlier["hash"]


async def test_the_export_can_be_verified_offline(api: Api) -> None:
    headers = _admin(api)
    with api.db() as s:
        ids = _world(s, make_user(s, role="clinician"))
        audit.record(
            s,
            actor="ana@clinic.example",
            action="threshold_set.approved",
            entity_type="threshold_set",
            entity_id=ids["threshold_set"],
            before={"status": "proposed", "W-S": 23.32},
            after={"status": "approved", "W-S": 21.5, "note": "Zürich ✓"},
        )
        _note(s, "auth.login", "user", ids["user"])
        _note(s, "=HYPERLINK(1)", "user", None)
    exported = await api.client.get(f"{API}/audit/export.jsonl", headers=headers)
    assert exported.status_code == 200
    assert exported.headers["content-type"].startswith("application/x-ndjson")
    assert 'attachment; filename="exotune-audit-' in exported.headers["content-disposition"]
    lines = [json.loads(line) for line in exported.text.splitlines()]
    assert len(lines) == 3  # factories write rows without audit entries
    assert lines[0]["prev_hash"] == audit.GENESIS_HASH  # the whole chain, oldest first
    _verify_offline(lines)
    assert lines[0]["subject_code"] == "S-017"
    assert lines[0]["after"]["note"] == "Zürich ✓"

    logins = await api.client.get(
        f"{API}/audit/export.jsonl", params={"include_logins": "false"}, headers=headers
    )
    assert [json.loads(line)["action"] for line in logins.text.splitlines()] == [
        "threshold_set.approved", "=HYPERLINK(1)"
    ]  # fmt: skip

    table = await api.client.get(
        f"{API}/audit/export.csv", params={"action": "threshold_set.approved"}, headers=headers
    )
    assert table.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(table.text)))
    assert len(rows) == 1
    assert rows[0]["hash"] == lines[0]["hash"]
    assert rows[0]["prev_hash"] == audit.GENESIS_HASH
    assert rows[0]["subject_code"] == "S-017"
    assert json.loads(rows[0]["after"]) == lines[0]["after"]
    formula = await api.client.get(
        f"{API}/audit/export.csv", params={"action": "=HYPERLINK(1)"}, headers=headers
    )
    assert list(csv.DictReader(io.StringIO(formula.text)))[0]["action"] == "'=HYPERLINK(1)"


async def test_a_large_export_is_written_in_batches(api: Api) -> None:
    with api.db() as s:
        for i in range(1_201):
            _note(s, "x.bulk", "user", i)
    exported = await api.client.get(f"{API}/audit/export.jsonl", headers=_admin(api))
    lines = [json.loads(line) for line in exported.text.splitlines()]
    assert len(lines) == 1_201
    _verify_offline(lines)


@pytest.mark.parametrize("path", ["", "/actions", "/export.jsonl", "/export.csv"])
@pytest.mark.parametrize("role", ["observer", "clinician"])
async def test_only_an_admin_reads_or_exports_the_log(api: Api, path: str, role: str) -> None:
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role=role)))
        _note(s, "x.secret", "user", 1)
    refused = await api.client.get(f"{API}/audit{path}", headers=headers)
    assert refused.status_code == 403
    assert "x.secret" not in refused.text
    anonymous = await api.client.get(f"{API}/audit{path}")
    assert anonymous.status_code == 401


async def test_a_nul_in_a_filter_is_refused_before_an_export_streams(api: Api) -> None:
    headers = _admin(api)
    for path in ("", "/export.jsonl", "/export.csv"):
        answer = await api.client.get(
            f"{API}/audit{path}", params={"action": "auth.lo\x00gin"}, headers=headers
        )
        assert answer.status_code == 422, (path, answer.text)
        assert "NUL" in answer.json()["detail"]
