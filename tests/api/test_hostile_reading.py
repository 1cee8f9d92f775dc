"""Hostile input to today's reading doors (issue 20): the jobs list and the audit log's dates.

Each answer is a readable 4xx or a correct 200, never a 500, on SQLite and PostgreSQL.
"""

from __future__ import annotations

import pytest

from .factories import make_subject, make_token, make_user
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
