"""A candidate a later step replaced, over HTTP on SQLite and PostgreSQL (issue 19, review 3).

Step 1's set stays proposed when step 2's becomes the run's candidate: the scoreboard judges
it on the trials its own step did not train on (``earlier_candidates``), and approving it must
acknowledge that live verdict's regressions as the current candidate's are. A step whose job
succeeds after its run ended records its set but sets no candidate; the run's lock orders the
step against an ending racing it.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import AsyncIterator
from typing import Any

import pytest
from sqlalchemy import select, text

from exotune.core.tuning.proof import judge_untrained
from exotune.server.db.engine import transaction
from exotune.server.db.models import (
    AuditEventRow,
    PersonalizationRunRow,
    PersonalizationStepRow,
    ThresholdSetRow,
    TuningJobRow,
)
from exotune.server.services import personalization
from exotune.server.services.approvals import LIVE_PREFIX
from exotune.server.services.personalization_end import end_run
from exotune.server.services.personalization_steps import lock_run
from exotune.server.settings import Settings

from .helpers import API, Api, serving
from .shadow_world import (
    BAD,
    GOOD,
    TABLE_I,
    World,
    add_step,
    approve,
    make_world,
    own_despite,
    record,
    stored,
    unthrottled,
)

pytestmark = pytest.mark.anyio


@pytest.fixture
async def api(settings: Settings) -> AsyncIterator[Api]:
    """The app on this test's database, the device rate limit lifted."""
    async with serving(unthrottled(settings)) as running:
        yield running


async def _recorded(
    api: Api, first: Any, second: Any, *, second_trained: bool
) -> tuple[World, int]:
    """Step 1 proposing ``first`` (trained on nothing), step 2 ``second`` (the candidate now),
    and the session's trial streamed, labelled and stopped; the world and step 2's set id."""
    with api.db() as s:
        world = make_world(s, candidate=first)
        second_id = add_step(s, world, second, trained_on_trial=second_trained)
    await record(api, world)
    return world, second_id


async def _scoreboard(api: Api, world: World) -> dict[str, Any]:
    answer = await api.client.get(
        f"{API}/personalization-runs/{world.run_id}/scoreboard", headers=world.clinician
    )
    assert answer.status_code == 200, answer.text
    return dict(answer.json())


def _approvals(api: Api, set_id: int) -> list[dict[str, Any]]:
    with api.db() as s:
        return [
            dict(a or {})
            for a in s.scalars(
                select(AuditEventRow.after).where(
                    AuditEventRow.action == "threshold_set.approved",
                    AuditEventRow.entity_id == str(set_id),
                )
            )
        ]


async def test_an_earlier_candidate_is_judged_on_the_trials_its_own_step_did_not_see(
    api: Api,
) -> None:
    world, second_id = await _recorded(api, BAD, GOOD, second_trained=True)
    first_id = world.candidate_id
    assert first_id is not None
    board = await _scoreboard(api, world)
    assert board["candidate"] == {"set_id": second_id, "version": 2, "step": 2}
    assert board["unseen"]["trial_ids"] == []  # step 2 trained on the only trial
    assert board["verdict"]["basis"] == "none"
    live = judge_untrained([stored()], TABLE_I, BAD, basis="live trials")
    assert live.regressions  # the bad set is worse on the trial step 1 did not train on
    [earlier] = board["earlier_candidates"]
    rows = {r["set_id"]: r for r in board["trials"][0]["rows"]}
    assert earlier == {
        "set_id": first_id,
        "version": 1,
        "step": 1,
        "unseen": {
            "trial_ids": [world.trial_id],
            "approved": _numbers(rows[None]),
            "candidate": _numbers(rows[first_id]),
        },
        "verdict": {
            "offered": False,
            "reason": live.reason,
            "basis": "live trials",
            "regressions": list(live.regressions),
            "gains": list(live.gains),
        },
        "ready_to_sign": False,
    }

    refused = await approve(api, world, None, first_id, version=2)
    assert refused.status_code == 409, refused.text
    live_phrases = [LIVE_PREFIX + p for p in live.regressions]
    assert all(p in refused.json()["detail"] for p in live_phrases)
    own = own_despite(api, first_id)
    only_own = await approve(api, world, own, first_id, version=2)
    assert only_own.status_code == 409, only_own.text
    assert LIVE_PREFIX + live.regressions[0] in only_own.json()["detail"]
    approved = await approve(api, world, own + live_phrases, first_id, version=2)
    assert approved.status_code == 200, approved.text
    assert approved.json()["status"] == "approved"
    [entry] = _approvals(api, first_id)
    assert entry["live_regressions"] == list(live.regressions)
    assert entry["despite"] == own + live_phrases
    with api.db() as s:
        run = s.get_one(PersonalizationRunRow, world.run_id)
        assert (run.status, run.end_reason, run.candidate_set_id) == (
            "ended",
            "approved",
            second_id,
        )
        assert s.get_one(ThresholdSetRow, second_id).status == "proposed"


async def test_the_current_candidate_still_needs_its_own_live_phrases(api: Api) -> None:
    world, second_id = await _recorded(api, GOOD, BAD, second_trained=False)
    board = await _scoreboard(api, world)
    live = judge_untrained([stored()], TABLE_I, BAD, basis="live trials")
    assert board["verdict"]["regressions"] == list(live.regressions)
    [earlier] = board["earlier_candidates"]
    assert (earlier["set_id"], earlier["ready_to_sign"]) == (world.candidate_id, True)
    assert earlier["verdict"]["regressions"] == []
    refused = await approve(api, world, None, second_id, version=2)
    assert refused.status_code == 409, refused.text
    own = own_despite(api, second_id)
    assert (await approve(api, world, own, second_id, version=2)).status_code == 409
    live_phrases = [LIVE_PREFIX + p for p in live.regressions]
    approved = await approve(api, world, own + live_phrases, second_id, version=2)
    assert approved.status_code == 200, approved.text
    [entry] = _approvals(api, second_id)
    assert entry["live_regressions"] == list(live.regressions)


async def test_an_earlier_candidate_offered_live_is_approved_as_it_is(api: Api) -> None:
    world, _ = await _recorded(api, GOOD, BAD, second_trained=False)
    assert world.candidate_id is not None
    needless = await approve(api, world, [LIVE_PREFIX + "anything"], world.candidate_id, version=2)
    assert needless.status_code == 409, needless.text
    assert "not one to approve despite anything" in needless.json()["detail"]
    approved = await approve(api, world, None, world.candidate_id, version=2)
    assert approved.status_code == 200, approved.text
    [entry] = _approvals(api, world.candidate_id)
    assert (entry["live_regressions"], entry["despite"]) == ([], [])


@pytest.mark.parametrize("attempts", [2, 8])
async def test_concurrent_approvals_of_an_earlier_candidate_sign_it_once(
    api: Api, attempts: int
) -> None:
    world, _ = await _recorded(api, BAD, GOOD, second_trained=True)
    first_id = world.candidate_id
    assert first_id is not None
    assert (await approve(api, world, None, first_id, version=2)).status_code == 409
    live = judge_untrained([stored()], TABLE_I, BAD, basis="live trials")
    despite = own_despite(api, first_id) + [LIVE_PREFIX + p for p in live.regressions]
    answers = await asyncio.gather(
        *(approve(api, world, despite, first_id, version=2) for _ in range(attempts))
    )
    codes = sorted(a.status_code for a in answers)
    assert codes[0] == 200, [a.text for a in answers]
    assert codes.count(200) == 1
    assert set(codes[1:]) <= {409, 412}, [a.text for a in answers]
    assert len(_approvals(api, first_id)) == 1
    with api.db() as s:
        ended = s.scalars(
            select(AuditEventRow.id).where(
                AuditEventRow.action == "personalization_run.ended",
                AuditEventRow.entity_id == str(world.run_id),
            )
        ).all()
    assert len(ended) == 1


def _numbers(row: dict[str, Any]) -> dict[str, Any]:
    keys = ("detected", "missed", "labelled", "false_switches", "wrong_mode_s", "labelled_s")
    return {k: row[k] for k in keys}


def _succeeded_step(api: Api, world: World) -> tuple[int, int]:
    """Step 2's job, succeeded with a proposed set, the runner not yet told; (job id, set id)."""
    with api.db() as s:
        run = s.get_one(PersonalizationRunRow, world.run_id)
        set_row = ThresholdSetRow(
            subject_id=world.subject_id,
            version=2,
            status="proposed",
            document=BAD.to_dict(),
            source_method="bo",
            metrics={},
            created_by=run.created_by,
        )
        s.add(set_row)
        s.flush()
        job = TuningJobRow(
            subject_id=world.subject_id,
            method="bo",
            pair="all",
            params={"personalization": {"run_id": run.id, "step": 2}},
            status="succeeded",
            result={"threshold_set": {"proposed": True, "id": set_row.id}},
            created_by=run.created_by,
        )
        s.add(job)
        s.flush()
        set_row.tuning_job_id = job.id
        s.add(PersonalizationStepRow(run_id=run.id, number=2, job_id=job.id, trial_ids=[]))
        return job.id, set_row.id


def _tell_runner(api: Api, job_id: int) -> None:
    """What the runner does once a step's job succeeded, in its own transaction."""
    with transaction(api.app.state.sessions) as s:
        personalization.step_succeeded(s, job=s.get_one(TuningJobRow, job_id))


async def test_a_step_that_succeeds_after_its_run_ended_sets_no_candidate(api: Api) -> None:
    with api.db() as s:
        world = make_world(s, candidate=GOOD)
    job_id, late_id = _succeeded_step(api, world)
    stopped = await api.client.post(
        f"{API}/personalization-runs/{world.run_id}/stop", headers=world.clinician
    )
    assert stopped.status_code == 200, stopped.text
    await asyncio.to_thread(_tell_runner, api, job_id)
    shown = await api.client.get(
        f"{API}/personalization-runs/{world.run_id}", headers=world.clinician
    )
    assert shown.json()["status"] == "ended"
    assert shown.json()["candidate"]["set_id"] == world.candidate_id
    with api.db() as s:
        step = s.scalars(
            select(PersonalizationStepRow).where(PersonalizationStepRow.number == 2)
        ).one()
        assert step.threshold_set_id == late_id  # recorded on the step
        candidates = s.scalars(
            select(AuditEventRow).where(AuditEventRow.action == "personalization_run.candidate")
        ).all()
    assert candidates == []


def _lock_waiters(api: Api) -> int:
    with api.db() as s:
        return int(
            s.scalar(
                text(
                    "SELECT count(*) FROM pg_stat_activity "
                    "WHERE datname = current_database() AND wait_event_type = 'Lock'"
                )
            )
            or 0
        )


async def test_a_step_finishing_while_an_ending_holds_the_run_waits_and_sets_none(
    api: Api,
) -> None:
    """The ending (a stop's, an approval's) holds the run's lock, uncommitted; the runner's
    step_succeeded waits for it and then sees the run ended (without the lock, PostgreSQL
    would read the run active and write the candidate after the ending committed)."""
    with api.db() as s:
        world = make_world(s, candidate=GOOD)
        postgres = s.get_bind().dialect.name == "postgresql"
    job_id, _ = _succeeded_step(api, world)
    failures: list[BaseException] = []

    def runner() -> None:
        try:
            _tell_runner(api, job_id)
        except BaseException as exc:  # reported by the test
            failures.append(exc)

    with transaction(api.app.state.sessions) as ending:
        run = lock_run(ending, world.run_id)
        assert run is not None
        assert end_run(ending, run, reason="stopped", actor="test")
        ending.flush()
        thread = threading.Thread(target=runner)
        thread.start()
        if postgres:  # commit only once the runner waits on the run's row
            for _ in range(12_000):  # a guard against a hang, not a time limit on the code
                if _lock_waiters(api):
                    break
                await asyncio.sleep(0.01)
            else:
                raise AssertionError("the runner never waited on the run's lock")
    await asyncio.to_thread(thread.join)
    assert failures == []
    with api.db() as s:
        run = s.get_one(PersonalizationRunRow, world.run_id)
        assert (run.status, run.candidate_set_id) == ("ended", world.candidate_id)
