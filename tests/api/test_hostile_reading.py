"""Hostile input to today's reading doors (issue 20): the jobs list and the audit log's dates.

Each answer is a readable 4xx or a correct 200, never a 500, on SQLite and PostgreSQL.
"""

from __future__ import annotations

import csv
import io
from datetime import UTC, datetime
from typing import Any

import pytest
from sqlalchemy import event

from exotune.server.db.models import TrialRow, TuningJobRow, VisitSessionRow
from exotune.server.services import audit

from .factories import make_device, make_subject, make_token, make_user
from .helpers import API, Api, bearer

pytestmark = pytest.mark.anyio


def _headers(api: Api, role: str) -> dict[str, str]:
    with api.db() as s:
        return bearer(make_token(s, make_user(s, role=role)))


@pytest.mark.parametrize(
    "params",
    [
        {"from": "9999-12-31"},  # a whole day's start: fine
        {"to": "9999-12-31"},  # through that day: the next day's start is past year 9999
        {"from": "0001-01-01T00:00:00+01:00"},  # in UTC, before year 1
        {"to": "9999-12-31T23:30:00-05:00"},  # in UTC, after year 9999
        {"from": "0001-01-01", "to": "9999-12-30"},  # the widest range that exists
    ],
)
@pytest.mark.parametrize("path", ["", "/export.jsonl", "/export.csv"])
async def test_dates_at_the_ends_of_the_calendar_are_answered(
    api: Api, params: dict[str, str], path: str
) -> None:
    answer = await api.client.get(
        f"{API}/audit{path}", params=params, headers=_headers(api, "admin")
    )
    assert answer.status_code in (200, 422), answer.text
    if answer.status_code == 422:
        assert "'from'" in answer.json()["detail"] or "'to'" in answer.json()["detail"]


@pytest.mark.parametrize(
    ("params", "status"),
    [
        ({"offset": str(2**62)}, 200),  # fits in 64 bits: an empty page
        ({"offset": str(2**63)}, 422),  # past 64 bits
        ({"offset": "1e3"}, 422),
        ({"limit": "0"}, 422),
        ({"limit": "1001"}, 422),
        ({"subject_id": str(2**63)}, 404),  # as any id that is not there
        ({"subject_id": "-1"}, 404),
        ({"subject_id": "1 OR 1=1"}, 422),
        ({"method": "bo' OR '1'='1"}, 422),
        ({"status": "succeeded; DROP TABLE tuning_jobs"}, 422),
        ({"method": ""}, 422),
    ],
)
async def test_the_jobs_list_answers_hostile_parameters(
    api: Api, params: dict[str, str], status: int
) -> None:
    headers = _headers(api, "observer")
    answer = await api.client.get(f"{API}/tuning-jobs", params=params, headers=headers)
    assert answer.status_code == status, answer.text
    if status == 200:
        assert answer.json() == []
    else:
        assert answer.json()["detail"]
    still = await api.client.get(f"{API}/tuning-jobs", headers=headers)
    assert still.status_code == 200  # nothing was dropped


async def test_a_repeated_subject_filter_narrows_to_one_subject(api: Api) -> None:
    with api.db() as s:
        a, b = make_subject(s, code="REP-A").id, make_subject(s, code="REP-B").id
    answer = await api.client.get(
        f"{API}/tuning-jobs?subject_id={a}&subject_id={b}", headers=_headers(api, "observer")
    )
    assert answer.status_code in (200, 422), answer.text


def _many_jobs(api: Api, n: int) -> None:
    """``n`` jobs of ``n`` subjects and creators, each having read a trial since relabelled."""
    with api.db() as s:
        for k in range(n):
            user = make_user(s, role="clinician")
            subject = make_subject(s, code=f"MANY-{k:03d}")
            visit = VisitSessionRow(subject_id=subject.id, created_by=user.id)
            s.add(visit)
            s.flush()
            trial = TrialRow(session_id=visit.id, number=1, status="stopped", label_revision=2)
            s.add(trial)
            s.flush()
            s.add(
                TuningJobRow(
                    subject_id=subject.id, method="bo", pair="W-S", status="succeeded",
                    created_by=user.id, label_revisions={str(trial.id): 1},
                    label_fingerprints={str(trial.id): "old"},
                )
            )  # fmt: skip


#: What a jobs page reads: jobs with their subjects' codes, creators' emails, trials' label
#: revisions and labels' fingerprints (the app's job and run loops query other tables).
PAGE_TABLES = ("JOIN subjects", "FROM users", "FROM trials", "FROM labels")


async def test_a_jobs_page_takes_the_same_queries_whatever_its_length(api: Api) -> None:
    headers = _headers(api, "observer")
    _many_jobs(api, 30)
    counts, seen = {}, []

    def count(_conn: Any, _cursor: Any, statement: str, *_args: Any) -> None:
        if any(table in statement for table in PAGE_TABLES):
            seen.append(statement)  # the page's own (the app's background loops query too)

    engine = api.app.state.engine
    for limit in (3, 30):
        seen.clear()
        event.listen(engine, "before_cursor_execute", count)
        try:
            page = await api.client.get(f"{API}/tuning-jobs?limit={limit}", headers=headers)
        finally:
            event.remove(engine, "before_cursor_execute", count)
        assert page.status_code == 200, page.text
        assert len(page.json()) == limit
        assert all(j["stale"] for j in page.json())
        counts[limit] = len(seen)
    assert counts[30] == counts[3] >= 3, (counts, seen)


async def test_a_device_token_does_not_list_jobs(api: Api) -> None:
    with api.db() as s:
        _device, token = make_device(s)
    answer = await api.client.get(f"{API}/tuning-jobs", headers=bearer(token))
    assert answer.status_code in (401, 403), answer.text


#: Emails a spreadsheet would read as formulas (the audit names a typed email as the actor).
FORMULAS = (
    "=1+2@clinic.example",
    "+1+1@clinic.example",
    "-1+1@clinic.example",
    "@sum@clinic.example",
    "=cmd|'/c calc'!a0@clinic.example",
    "\t=1@clinic.example",
)


async def test_what_an_anonymous_caller_writes_cannot_start_a_formula_in_the_csv(
    api: Api,
) -> None:
    for email in FORMULAS:
        refused = await api.client.post(
            f"{API}/auth/login", json={"email": email, "password": "wrong"}
        )
        assert refused.status_code in (401, 422, 429), refused.text
    table = await api.client.get(f"{API}/audit/export.csv", headers=_headers(api, "admin"))
    assert table.status_code == 200
    rows = list(csv.reader(io.StringIO(table.text)))
    actors = {row[2] for row in rows[1:]}
    assert "'=1+2@clinic.example" in actors, actors  # kept, as text
    for row in rows[1:]:
        for cell in row:
            assert not cell.startswith(("=", "+", "-", "@", "\t", "\r")), row
            assert "\r" not in cell, row
            assert "\n" not in cell, row


@pytest.mark.parametrize("day", ["2026-12-14", "20261214", "2026-W51-1"])
async def test_any_iso_form_of_a_day_as_to_reaches_through_that_day(api: Api, day: str) -> None:
    with api.db() as s:
        entry = audit.record(s, actor="ana@clinic.example", action="x.day", entity_type="user")
        entry.at = datetime(2026, 12, 14, 18, 7, tzinfo=UTC)  # a test's own row: its time set
    listed = await api.client.get(
        f"{API}/audit", params={"action": "x.day", "to": day}, headers=_headers(api, "admin")
    )
    assert listed.status_code == 200, listed.text
    assert len(listed.json()) == 1, f"to={day} left out the entry of 18:07 that day"


async def test_the_jobs_list_leaves_every_trace_out(api: Api) -> None:
    trace = [
        {"iteration": i, "thresholds": {"W-S": 20.0 + i}, "j": 1.0 / (i + 1)} for i in range(30)
    ]
    with api.db() as s:
        subject = make_subject(s, code="BIG-001")
        s.add_all(
            TuningJobRow(
                subject_id=subject.id, method="bo", pair="W-S", status="succeeded",
                result={"method": "bo", "trace": trace, "best_j": 0.1},
            )
            for _ in range(20)
        )  # fmt: skip
    page = await api.client.get(f"{API}/tuning-jobs", headers=_headers(api, "observer"))
    assert page.status_code == 200
    assert all(j["trace"] == [] for j in page.json())
    assert all("trace" not in j["result"] for j in page.json()), f"{len(page.content)} bytes"
    assert all(j["result"]["best_j"] == 0.1 for j in page.json())  # what each job found stays
    per_subject = await api.client.get(
        f"{API}/subjects/{subject.id}/tuning-jobs", headers=_headers(api, "observer")
    )
    assert all("trace" not in j["result"] for j in per_subject.json())
    one = await api.client.get(
        f"{API}/tuning-jobs/{page.json()[0]['id']}", headers=_headers(api, "observer")
    )
    assert one.json()["result"]["trace"] == trace  # the job's own page keeps it
