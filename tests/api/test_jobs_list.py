"""``GET /tuning-jobs``: every subject's jobs, to compare runs across subjects (issue 20).

Newest first, each with its subject's code; narrowed by subject, method and status, with
clear 4xx answers for what is not there; paged; any logged-in user reads it, no one else.
Through HTTP on the real databases.
"""

from __future__ import annotations

from datetime import timedelta

import pytest

from exotune.server.db.base import utcnow
from exotune.server.db.models import TuningJobRow

from .factories import make_subject, make_token, make_user
from .helpers import API, Api, bearer

pytestmark = pytest.mark.anyio


def _jobs(api: Api) -> tuple[dict[str, str], dict[str, int], list[int]]:
    """An observer's headers, two subjects, and five jobs of them (ids oldest first)."""
    with api.db() as s:
        observer = bearer(make_token(s, make_user(s, role="observer")))
        clinician = make_user(s, role="clinician")
        subjects = {code: make_subject(s, code=code).id for code in ("LAB-A", "LAB-B")}
        start = utcnow() - timedelta(hours=1)
        plan = [
            ("LAB-A", "bo", "W-SA/SA-W", "succeeded"),
            ("LAB-B", "gsa", "W-SA/SA-W", "succeeded"),
            ("LAB-A", "sba", "all", "failed"),
            ("LAB-B", "bo", "W-SD/SD-W", "queued"),
            ("LAB-A", "gsa", "W-S/S-W", "cancelled"),
        ]
        rows = [
            TuningJobRow(
                subject_id=subjects[code], method=method, pair=pair, status=status,
                created_by=clinician.id, created_at=start + timedelta(minutes=k),
            )
            for k, (code, method, pair, status) in enumerate(plan)
        ]  # fmt: skip
        s.add_all(rows)
        s.flush()
        return observer, subjects, [r.id for r in rows]


async def test_every_subjects_jobs_newest_first_with_their_codes(api: Api) -> None:
    headers, subjects, ids = _jobs(api)
    listed = await api.client.get(f"{API}/tuning-jobs", headers=headers)
    assert listed.status_code == 200, listed.text
    jobs = listed.json()
    assert [j["id"] for j in jobs] == ids[::-1]
    assert [j["subject_code"] for j in jobs] == ["LAB-A", "LAB-B", "LAB-A", "LAB-B", "LAB-A"]
    assert all(j["trace"] == [] for j in jobs)
    assert all(j["created_by_email"].startswith("clinician-") for j in jobs)
    one = await api.client.get(f"{API}/tuning-jobs/{ids[1]}", headers=headers)
    assert one.json()["subject_code"] == "LAB-B"  # the single job names its subject too
    per_subject = await api.client.get(
        f"{API}/subjects/{subjects['LAB-B']}/tuning-jobs", headers=headers
    )
    assert [j["subject_code"] for j in per_subject.json()] == ["LAB-B", "LAB-B"]


async def test_narrowed_by_subject_method_and_status_and_paged(api: Api) -> None:
    headers, subjects, ids = _jobs(api)

    async def listed(**params: object) -> list[int]:
        response = await api.client.get(f"{API}/tuning-jobs", params=params, headers=headers)
        assert response.status_code == 200, response.text
        return [j["id"] for j in response.json()]

    assert await listed(subject_id=subjects["LAB-A"]) == [ids[4], ids[2], ids[0]]
    assert await listed(method="gsa") == [ids[4], ids[1]]
    assert await listed(status="succeeded") == [ids[1], ids[0]]
    assert await listed(subject_id=subjects["LAB-B"], method="bo", status="queued") == [ids[3]]
    assert await listed(method="bo", status="cancelled") == []
    assert await listed(limit=2) == [ids[4], ids[3]]
    assert await listed(limit=2, offset=2) == [ids[2], ids[1]]


async def test_unknown_filters_and_no_login_are_refused_clearly(api: Api) -> None:
    headers, _subjects, _ids = _jobs(api)
    answers = {
        "method": await api.client.get(
            f"{API}/tuning-jobs", params={"method": "annealing"}, headers=headers
        ),
        "status": await api.client.get(
            f"{API}/tuning-jobs", params={"status": "done"}, headers=headers
        ),
        "subject": await api.client.get(
            f"{API}/tuning-jobs", params={"subject_id": 999_999}, headers=headers
        ),
        "limit": await api.client.get(f"{API}/tuning-jobs", params={"limit": 0}, headers=headers),
    }
    assert answers["method"].status_code == 422
    assert "Unknown method 'annealing'" in answers["method"].json()["detail"]
    assert answers["status"].status_code == 422
    assert "Unknown job status 'done'" in answers["status"].json()["detail"]
    assert answers["subject"].status_code == 404
    assert "999999" in answers["subject"].json()["detail"]
    assert answers["limit"].status_code == 422
    assert (await api.client.get(f"{API}/tuning-jobs")).status_code == 401
