"""Approval is one atomic state change (issue 17, finding 1), on SQLite and PostgreSQL.

Concurrent requests really overlap here: the routes are synchronous, so the app runs each in
its own threadpool thread, on its own database connection. Before the fix, on SQLite two
proposed sets of one subject approved at the same moment both ended ``approved``, and on
both databases 8 concurrent sends of one approval all got 200 and wrote 8 audit entries.
"""

from __future__ import annotations

import asyncio
from typing import Any

import pytest
from sqlalchemy import func, select

from exotune.core.types import ThresholdSet
from exotune.server.db.models import AuditEventRow, ThresholdSetRow
from exotune.server.services.set_verdicts import UNPROVEN
from exotune.server.services.threshold_sets import add_proposed

from .factories import PASSWORD, make_subject, make_token, make_user
from .helpers import API, Api, acknowledging, bearer

pytestmark = pytest.mark.anyio
SENDS = 8
ROUNDS = 3  # a race lost once is a race: each round on fresh sets
SIGNATURE = {"password": PASSWORD, "meaning": "approved for use"}


def _approval(row: dict[str, Any]) -> dict[str, Any]:
    """The body approving ``row``: it is unproven (no trials), so that is confirmed."""
    return SIGNATURE | acknowledging(row)


async def _world(api: Api, n_sets: int) -> tuple[dict[str, str], int, list[dict[str, Any]]]:
    """A clinician, a subject without trials and ``n_sets`` proposed (unproven) sets of it."""
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s).id
    sets = []
    for k in range(n_sets):
        made = await api.client.post(
            f"{API}/subjects/{subject_id}/threshold-sets",
            json={"thresholds": {"W-SD": 5.0 + k}},
            headers=clinician,
        )
        assert made.status_code == 201, made.text
        sets.append(made.json())
    return clinician, subject_id, sets


def _count(api: Api, *where: Any) -> int:
    with api.db() as s:
        return int(s.scalar(select(func.count()).select_from(AuditEventRow).where(*where)) or 0)


def _statuses(api: Api, subject_id: int) -> list[str]:
    with api.db() as s:
        query = select(ThresholdSetRow.status).where(ThresholdSetRow.subject_id == subject_id)
        return sorted(s.scalars(query.order_by(ThresholdSetRow.version)))


async def test_concurrent_sends_of_one_approval_approve_it_once(api: Api) -> None:
    for _ in range(ROUNDS):
        clinician, subject_id, (proposed,) = await _world(api, 1)
        url = f"{API}/threshold-sets/{proposed['id']}/approve"
        headers = clinician | {"If-Match": f'"{proposed["version"]}"'}
        answers = await asyncio.gather(
            *(api.client.post(url, json=_approval(proposed), headers=headers) for _ in range(SENDS))
        )
        codes = sorted(a.status_code for a in answers)
        assert codes.count(200) == 1, [(a.status_code, a.text) for a in answers]
        assert set(codes) <= {200, 409, 412}, codes
        assert _statuses(api, subject_id) == ["approved"]
        entries = _count(
            api,
            AuditEventRow.action == "threshold_set.approved",
            AuditEventRow.entity_id == str(proposed["id"]),
        )
        assert entries == 1


async def test_two_sets_of_one_subject_approved_at_once_leave_one_approved(api: Api) -> None:
    for _ in range(ROUNDS):
        clinician, subject_id, sets = await _world(api, 2)
        headers = clinician | {"If-Match": f'"{len(sets)}"'}
        answers = await asyncio.gather(
            *(
                api.client.post(
                    f"{API}/threshold-sets/{row['id']}/approve",
                    json=_approval(row),
                    headers=headers,
                )
                for row in sets
                for _ in range(SENDS // 2)
            )
        )
        codes = [a.status_code for a in answers]
        assert set(codes) <= {200, 409, 412}, [(a.status_code, a.text) for a in answers]
        statuses = _statuses(api, subject_id)
        assert statuses.count("approved") == 1, statuses
        approved_entries = _count(
            api,
            AuditEventRow.action == "threshold_set.approved",
            AuditEventRow.entity_id.in_([str(row["id"]) for row in sets]),
        )
        assert approved_entries == codes.count(200)  # each 200 once in the trail, nothing more
        assert codes.count(200) in (1, 2)  # v1 then v2 (v2 supersedes v1), or v2 only


async def test_an_approval_and_a_rejection_at_once_end_in_one_of_them(api: Api) -> None:
    for _ in range(ROUNDS):
        clinician, subject_id, (proposed,) = await _world(api, 1)
        base = f"{API}/threshold-sets/{proposed['id']}"
        headers = clinician | {"If-Match": f'"{proposed["version"]}"'}
        answers = await asyncio.gather(
            *(
                api.client.post(f"{base}/approve", json=_approval(proposed), headers=headers)
                if k % 2
                else api.client.post(f"{base}/reject", json={"reason": "no"}, headers=clinician)
                for k in range(SENDS)
            )
        )
        codes = [a.status_code for a in answers]
        assert codes.count(200) == 1, [(a.status_code, a.text) for a in answers]
        (status,) = _statuses(api, subject_id)
        winner = next(a for a in answers if a.status_code == 200)
        assert winner.json()["status"] == status
        decided = _count(
            api,
            AuditEventRow.action.in_(["threshold_set.approved", "threshold_set.rejected"]),
            AuditEventRow.entity_id == str(proposed["id"]),
        )
        assert decided == 1


async def test_concurrent_proposals_each_get_their_own_version(api: Api) -> None:
    """Proposing is a write under the same lock: no two proposals take one version number."""
    clinician, subject_id, _ = await _world(api, 0)
    answers = await asyncio.gather(
        *(
            api.client.post(
                f"{API}/subjects/{subject_id}/threshold-sets",
                json={"thresholds": {"W-SD": 5.0 + k / 10}},
                headers=clinician,
            )
            for k in range(SENDS)
        )
    )
    assert [a.status_code for a in answers] == [201] * SENDS, [a.text for a in answers]
    assert sorted(a.json()["version"] for a in answers) == list(range(1, SENDS + 1))


async def test_concurrent_approvals_of_a_set_without_a_verdict_judge_and_approve_it_once(
    api: Api,
) -> None:
    """A set no job judged (imported, manual from an older server) is judged at approval
    (issue 16); eight sends at once, each naming what it is approved despite, still make one
    approval and one verdict in the trail."""
    for _ in range(ROUNDS):
        with api.db() as s:
            clinician = bearer(make_token(s, make_user(s, role="clinician")))
            subject = make_subject(s)
            document = ThresholdSet.default(subject.exo_model).to_dict()
            document["thresholds"]["W-SD"] = 9.0
            row = add_proposed(
                s,
                subject=subject,
                thresholds=ThresholdSet.from_dict(document),
                source_method="manual",
                actor="t",
            )
            set_id, subject_id, version = row.id, subject.id, row.version
        body = SIGNATURE | {"approve_despite": [UNPROVEN]}
        headers = clinician | {"If-Match": f'"{version}"'}
        url = f"{API}/threshold-sets/{set_id}/approve"
        answers = await asyncio.gather(
            *(api.client.post(url, json=body, headers=headers) for _ in range(SENDS))
        )
        codes = sorted(a.status_code for a in answers)
        assert codes.count(200) == 1, [(a.status_code, a.text) for a in answers]
        assert set(codes) <= {200, 409, 412}, codes
        assert _statuses(api, subject_id) == ["approved"]
        for action in ("threshold_set.approved", "threshold_set.judged"):
            entries = _count(
                api, AuditEventRow.action == action, AuditEventRow.entity_id == str(set_id)
            )
            assert entries == 1, action
