"""Personalization runs over HTTP on SQLite and PostgreSQL: start, stop, labels done, ends.

Validation and authorization of every endpoint, the audit entries, and the endings that do
not need a step (stop, session end); concurrent starts leave one active run.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import pytest
from sqlalchemy import func, select

from exotune.server.db.models import AuditEventRow, PersonalizationRunRow
from exotune.server.settings import Settings

from .helpers import API, Api, serving
from .personalization_world import PAIR, make_world, start_run, thread_pool

pytestmark = pytest.mark.anyio


@pytest.fixture
async def api(settings: Settings) -> AsyncIterator[Api]:
    """The app with its jobs in threads."""
    async with serving(thread_pool(settings)) as running:
        yield running


def _audit(api: Api, action: str, entity_id: int) -> list[AuditEventRow]:
    with api.db() as s:
        rows = list(
            s.scalars(
                select(AuditEventRow)
                .where(AuditEventRow.action == action, AuditEventRow.entity_id == str(entity_id))
                .order_by(AuditEventRow.id)
            )
        )
        s.expunge_all()
    return rows


@pytest.mark.parametrize(
    ("body", "words"),
    [
        ({"pairs": ["W-XX"]}, "Unknown pair 'W-XX'"),
        ({"pairs": ["W-SD", "SD"]}, "named twice"),
        ({"pairs": []}, "at least one pair"),
        ({"pairs": ["all", "W-SD"]}, '"all" already names every pair'),
        ({"method": "magic"}, "Unknown method 'magic'"),
        ({"budget_per_pair": 1}, "greater than or equal to 2"),
        ({"step_iterations": 501}, "less than or equal to 500"),
        ({"quiet_s": 0}, "greater than or equal to 0.1"),
        # a hostile list: refused by its length, and the answer does not quote it back
        ({"pairs": ["W-SD/SD-W"] * 100_000}, "at most 4 items"),
        ({"pairs": ["x" * 100_000]}, "at most 32 characters"),
    ],
)
async def test_bad_run_requests_are_refused_with_the_reason(
    api: Api, body: dict[str, object], words: str
) -> None:
    world = await make_world(api, n_trials=0)
    answer = await api.client.post(
        f"{API}/sessions/{world.session_id}/personalization-runs",
        json=body,
        headers=world.clinician,
    )
    assert answer.status_code == 422, answer.text[:500]
    assert words in str(answer.json()["detail"])
    assert len(answer.content) < 2_000, answer.text[:500]
    with api.db() as s:
        assert s.scalar(select(func.count()).select_from(PersonalizationRunRow)) == 0


async def test_a_run_starts_shows_lists_and_stops(api: Api) -> None:
    world = await make_world(api, n_trials=0)
    url = f"{API}/sessions/{world.session_id}/personalization-runs"
    refused = await api.client.post(url, json={}, headers=world.observer)
    assert refused.status_code == 403, refused.text
    missing = await api.client.post(
        f"{API}/sessions/999999/personalization-runs", json={}, headers=world.clinician
    )
    assert missing.status_code == 404, missing.text
    assert "no session with id 999999" in missing.text

    started = await api.client.post(url, json={}, headers=world.clinician)
    assert started.status_code == 201, started.text
    run = started.json()
    assert {k: run[k] for k in ("session_id", "subject_id", "subject_code", "method")} == {
        "session_id": world.session_id,
        "subject_id": world.subject_id,
        "subject_code": world.code,
        "method": "bo",
    }
    assert run["pairs"] == ["W-S/S-W", "W-SA/SA-W", "W-SD/SD-W"]
    assert (run["budget_per_pair"], run["step_iterations"], run["quiet_s"]) == (30, 10, 20.0)
    assert (run["status"], run["end_reason"], run["ended_at"]) == ("active", None, None)
    assert run["evaluations"] == {"W-S/S-W": 0, "W-SA/SA-W": 0, "W-SD/SD-W": 0}
    assert (run["candidate"], run["steps"]) == (None, [])
    assert run["created_by_email"].startswith("clinician-")
    assert "mark its labels done" in run["waiting_for"]

    again = await api.client.post(url, json={"pairs": "W-SD"}, headers=world.clinician)
    assert again.status_code == 409, again.text
    assert f"active personalization run already (run {run['id']})" in again.text

    shown = await api.client.get(f"{API}/personalization-runs/{run['id']}", headers=world.observer)
    assert shown.status_code == 200, shown.text
    assert shown.json() == run
    assert (
        await api.client.get(f"{API}/personalization-runs/0", headers=world.observer)
    ).status_code == 404

    stop = f"{API}/personalization-runs/{run['id']}/stop"
    assert (await api.client.post(stop, headers=world.observer)).status_code == 403
    stopped = await api.client.post(stop, headers=world.clinician)
    assert stopped.status_code == 200, stopped.text
    assert (stopped.json()["status"], stopped.json()["end_reason"]) == ("ended", "stopped")
    assert "a clinician stopped it" in stopped.json()["waiting_for"]
    twice = await api.client.post(stop, headers=world.clinician)
    assert twice.status_code == 409, twice.text
    assert "ended already (stopped)" in twice.text

    second = await api.client.post(url, json={"pairs": ["all"]}, headers=world.clinician)
    assert second.status_code == 201, second.text
    listed = await api.client.get(url, headers=world.observer)
    assert listed.status_code == 200, listed.text
    assert [r["id"] for r in listed.json()] == [second.json()["id"], run["id"]]

    [began] = _audit(api, "personalization_run.started", run["id"])
    assert began.after is not None
    assert began.after["pairs"] == run["pairs"]
    [ended] = _audit(api, "personalization_run.ended", run["id"])
    assert ended.after is not None
    assert ended.after["reason"] == "stopped"
    assert ended.actor.startswith("clinician-")


async def test_labels_done_marks_a_stopped_trial_once(api: Api) -> None:
    world = await make_world(api, n_trials=1)
    (trial_id,) = world.trial_ids
    assert (
        await api.client.post(f"{API}/trials/999999/labels-done", headers=world.observer)
    ).status_code == 404
    recording = await api.client.post(
        f"{API}/sessions/{world.session_id}/trials", headers=world.clinician
    )
    assert recording.status_code == 201, recording.text
    busy = await api.client.post(
        f"{API}/trials/{recording.json()['id']}/labels-done", headers=world.observer
    )
    assert busy.status_code == 409, busy.text
    assert "still recording: stop it before marking its labels done" in busy.text

    before = await api.client.get(f"{API}/trials/{trial_id}", headers=world.observer)
    assert before.json()["labels_done_at"] is None
    done = await api.client.post(f"{API}/trials/{trial_id}/labels-done", headers=world.observer)
    assert done.status_code == 200, done.text
    assert done.json()["labels_done_at"] is not None
    again = await api.client.post(f"{API}/trials/{trial_id}/labels-done", headers=world.observer)
    assert again.json()["labels_done_at"] == done.json()["labels_done_at"]
    shown = await api.client.get(f"{API}/trials/{trial_id}", headers=world.observer)
    assert shown.json()["labels_done_at"] == done.json()["labels_done_at"]
    [entry] = _audit(api, "trial.labels_done", trial_id)
    assert entry.actor.startswith("observer-")


async def test_ending_the_session_ends_its_run_and_refuses_a_new_one(api: Api) -> None:
    world = await make_world(api, n_trials=0)
    run = await start_run(api, world)
    ended = await api.client.post(f"{API}/sessions/{world.session_id}/end", headers=world.clinician)
    assert ended.status_code == 200, ended.text
    shown = await api.client.get(f"{API}/personalization-runs/{run['id']}", headers=world.observer)
    assert (shown.json()["status"], shown.json()["end_reason"]) == ("ended", "session_ended")
    [entry] = _audit(api, "personalization_run.ended", run["id"])
    assert entry.after is not None
    assert entry.after["reason"] == "session_ended"
    late = await api.client.post(
        f"{API}/sessions/{world.session_id}/personalization-runs",
        json={},
        headers=world.clinician,
    )
    assert late.status_code == 409, late.text
    assert "ended at" in late.text


@pytest.mark.parametrize("sends", [2, 8])
async def test_concurrent_starts_leave_one_active_run(api: Api, sends: int) -> None:
    world = await make_world(api, n_trials=0)
    url = f"{API}/sessions/{world.session_id}/personalization-runs"
    answers = await asyncio.gather(
        *(
            api.client.post(url, json={"pairs": [PAIR.value]}, headers=world.clinician)
            for _ in range(sends)
        )
    )
    codes = sorted(a.status_code for a in answers)
    assert codes == [201] + [409] * (sends - 1), [(a.status_code, a.text) for a in answers]
    with api.db() as s:
        runs = s.scalars(select(PersonalizationRunRow.status)).all()
    assert runs == ["active"]
    with api.db() as s:
        started = s.scalar(
            select(func.count())
            .select_from(AuditEventRow)
            .where(AuditEventRow.action == "personalization_run.started")
        )
    assert started == 1


@pytest.mark.parametrize("sends", [2, 8])
async def test_concurrent_stops_and_labels_done_each_happen_once(api: Api, sends: int) -> None:
    world = await make_world(api, n_trials=1)
    run = await start_run(api, world)
    (trial_id,) = world.trial_ids
    done = await asyncio.gather(
        *(
            api.client.post(f"{API}/trials/{trial_id}/labels-done", headers=world.observer)
            for _ in range(sends)
        )
    )
    assert [a.status_code for a in done] == [200] * sends, [a.text for a in done]
    assert len({a.json()["labels_done_at"] for a in done}) == 1
    assert len(_audit(api, "trial.labels_done", trial_id)) == 1
    stops = await asyncio.gather(
        *(
            api.client.post(f"{API}/personalization-runs/{run['id']}/stop", headers=world.clinician)
            for _ in range(sends)
        )
    )
    codes = sorted(a.status_code for a in stops)
    assert codes == [200] + [409] * (sends - 1), [(a.status_code, a.text) for a in stops]
    assert len(_audit(api, "personalization_run.ended", run["id"])) == 1
