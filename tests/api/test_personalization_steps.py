"""Steps of a personalization run over HTTP, on SQLite and PostgreSQL.

A step starts when a trial's labels are marked done or stay unchanged for quiet_s after its
stop; step 2 continues step 1 (its points re-evaluated on the grown trials: exactly the
strict J there); the budget ends the run; an approval ends it; two sweeps make one step.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator

import pytest
from sqlalchemy import func, select

from exotune.core.types import ThresholdSet
from exotune.server.db.base import utcnow
from exotune.server.db.models import (
    AuditEventRow,
    PersonalizationStepRow,
    ThresholdSetRow,
    TrialRow,
    TuningJobRow,
)
from exotune.server.jobs.step_sweep import sweep_runs
from exotune.server.settings import Settings

from .factories import PASSWORD, make_device
from .helpers import API, Api, acknowledging_stored, bearer, serving
from .personalization_world import (
    PAIR,
    World,
    labels_done,
    make_world,
    objective_on,
    observations,
    outlier_trials,
    run_until,
    start_run,
    step_done,
    thread_pool,
)
from .trialdata import bounds, gt_labels, json_chunk

pytestmark = pytest.mark.anyio
STEP = 6


@pytest.fixture
async def api(settings: Settings) -> AsyncIterator[Api]:
    """The app with its jobs in threads."""
    async with serving(thread_pool(settings)) as running:
        yield running


async def test_step_two_continues_step_one_on_the_grown_trials(api: Api) -> None:
    world = await make_world(api, n_trials=3)
    t1, t2, t3 = world.trial_ids
    run = await start_run(api, world, step_iterations=STEP, budget_per_pair=40)
    assert run["steps"] == []  # no trial's labels are done, and the quiet time is an hour

    await labels_done(api, world, t1)
    run = await run_until(api, world, run["id"], step_done(1), "step 1")
    [one] = run["steps"]
    assert one["job_status"] == "succeeded", one
    assert (one["number"], one["trial_ids"]) == (1, [t1])
    assert one["best_j_per_trial"] == one["best_j"]  # one trial
    assert one["evaluations"] == {PAIR.value: STEP}
    assert run["evaluations"] == {PAIR.value: STEP}
    assert one["set_id"] is not None, one["reason"]
    assert run["candidate"] == {
        "set_id": one["set_id"],
        "version": run["candidate"]["version"],
        "step": 1,
        "thresholds": one["thresholds"],
    }
    go, back = (t.value for t in PAIR.transitions)
    assert set(one["changed"]) <= {go, back}
    assert one["changed"]
    first = observations(api, one["job_id"])
    assert first[0].source == "current"

    await labels_done(api, world, t2)
    run = await run_until(api, world, run["id"], step_done(2), "step 2")
    two = run["steps"][1]
    assert two["job_status"] == "succeeded", two
    assert (two["number"], two["trial_ids"]) == (2, [t1, t2])
    assert two["best_j_per_trial"] == {PAIR.value: two["best_j"][PAIR.value] / 2}
    second = observations(api, two["job_id"])
    candidate = (one["thresholds"][go], one["thresholds"][back])
    earlier = [tuple(o.x) for o in first]
    if candidate not in earlier:
        earlier.append(candidate)  # the candidate is the searched point moved to its centre
    n_earlier = len(earlier)
    assert two["evaluations"] == {PAIR.value: n_earlier + STEP}
    assert [tuple(o.x) for o in second[:n_earlier]] == earlier
    assert [o.source for o in second[:n_earlier]] == ["earlier"] * n_earlier
    assert {o.source for o in second[n_earlier:]} == {"model"}  # no Halton point again
    grown = objective_on(api, world.subject_id, [t1, t2], PAIR)
    assert [o.y for o in second[:n_earlier]] == [grown(x) for x in earlier]
    job = await api.client.get(f"{API}/tuning-jobs/{two['job_id']}", headers=world.observer)
    assert job.json()["params"]["personalization"] == {"run_id": run["id"], "step": 2}
    assert job.json()["params"]["train_trial_ids"] == [t1, t2]
    result = job.json()["result"]
    assert grown(
        (result["thresholds"]["thresholds"][go], result["thresholds"]["thresholds"][back])
    ) <= grown(candidate)
    if two["set_id"] is not None:
        assert run["candidate"]["set_id"] == two["set_id"]
        shown = await api.client.get(
            f"{API}/subjects/{world.subject_id}/threshold-sets", headers=world.observer
        )
        by_id = {s["id"]: s for s in shown.json()}
        assert by_id[two["set_id"]]["personalization"] == {"run_id": run["id"], "step": 2}
        assert by_id[one["set_id"]]["personalization"] == {"run_id": run["id"], "step": 1}
    else:
        assert run["candidate"]["set_id"] == one["set_id"]  # kept, and the step says why
        assert two["reason"].startswith("No threshold set proposed")
    with api.db() as s:
        queued = s.scalars(
            select(AuditEventRow.after)
            .where(
                AuditEventRow.action == "personalization_run.step_queued",
                AuditEventRow.entity_id == str(run["id"]),
            )
            .order_by(AuditEventRow.id)
        ).all()
    assert [e["step"] for e in queued if e] == [1, 2]
    assert t3 not in two["trial_ids"]


async def test_a_quiet_stopped_trial_starts_a_step_without_labels_done(api: Api) -> None:
    world = await make_world(api, n_trials=1)
    run = await start_run(api, world, step_iterations=3, budget_per_pair=20, quiet_s=0.2)
    run = await run_until(api, world, run["id"], step_done(1), "the step after the quiet time")
    [one] = run["steps"]
    assert one["trial_ids"] == world.trial_ids
    assert one["job_status"] == "succeeded", one
    trial = await api.client.get(f"{API}/trials/{world.trial_ids[0]}", headers=world.observer)
    assert trial.json()["labels_done_at"] is None


async def test_the_budget_ends_the_run_after_the_step_that_spends_it(api: Api) -> None:
    world = await make_world(api, n_trials=3)
    t1, t2, t3 = world.trial_ids
    run = await start_run(api, world, step_iterations=STEP, budget_per_pair=STEP + 2)
    await labels_done(api, world, t1)
    await run_until(api, world, run["id"], step_done(1), "step 1")
    await labels_done(api, world, t2)
    run = await run_until(api, world, run["id"], lambda r: r["status"] == "ended", "the end")
    assert run["end_reason"] == "budget"
    assert len(run["steps"]) == 2
    assert run["evaluations"] == {PAIR.value: STEP + 2}
    assert "evaluation budget is spent" in run["waiting_for"]
    with api.db() as s:
        [entry] = s.scalars(
            select(AuditEventRow.after).where(
                AuditEventRow.action == "personalization_run.ended",
                AuditEventRow.entity_id == str(run["id"]),
            )
        ).all()
    assert entry is not None
    assert (entry["reason"], entry["end_reason"]) == ("budget", "budget")
    await labels_done(api, world, t3)
    assert sweep_runs(api.app.state.sessions, api.app.state.job_queue) == []
    shown = await api.client.get(f"{API}/personalization-runs/{run['id']}", headers=world.observer)
    assert len(shown.json()["steps"]) == 2


async def test_approving_a_set_of_the_subject_ends_the_run(api: Api) -> None:
    world = await make_world(api, n_trials=1)
    run = await start_run(api, world, step_iterations=3, budget_per_pair=30)
    await labels_done(api, world, world.trial_ids[0])
    run = await run_until(api, world, run["id"], step_done(1), "step 1")
    # (Once in CI, under a doubled load, step 1 was done without a candidate: say how.)
    assert run["steps"][0]["job_status"] == "succeeded", run
    assert run["candidate"] is not None, run
    set_id = run["candidate"]["set_id"]
    version = run["candidate"]["version"]
    table_i = ThresholdSet.default("ewalk").to_dict()["thresholds"]  # make_subject's model
    assert run["started_from"] == {"set_id": None, "version": None, "thresholds": table_i}
    step_one = run["steps"][0]
    assert step_one["changed"] == {
        t: [table_i[t], v] for t, v in step_one["thresholds"].items() if v != table_i[t]
    }
    approved = await api.client.post(
        f"{API}/threshold-sets/{set_id}/approve",
        json={"password": PASSWORD, "meaning": "approved for use"}
        | acknowledging_stored(api, set_id),
        headers=world.clinician | {"If-Match": f'"{version}"'},
    )
    assert approved.status_code == 200, approved.text
    shown = await api.client.get(f"{API}/personalization-runs/{run['id']}", headers=world.observer)
    assert (shown.json()["status"], shown.json()["end_reason"]) == ("ended", "approved")
    # The ended run still compares its candidate with what the device ran during the run
    # (the Table I defaults), not with the set its approval made the approved one.
    assert shown.json()["started_from"] == run["started_from"]
    assert shown.json()["steps"][0]["changed"] == step_one["changed"]
    board = await api.client.get(
        f"{API}/personalization-runs/{run['id']}/scoreboard", headers=world.observer
    )
    assert board.status_code == 200, board.text
    assert board.json()["approved"] == {"set_id": None, "version": None}
    assert board.json()["candidate"]["set_id"] == set_id
    with api.db() as s:
        entry = s.scalars(
            select(AuditEventRow).where(
                AuditEventRow.action == "personalization_run.ended",
                AuditEventRow.entity_id == str(run["id"]),
            )
        ).one()
        assert entry.after is not None
        assert entry.after["reason"] == "approved"
        assert entry.actor.startswith("clinician-")
        assert s.get_one(ThresholdSetRow, set_id).status == "approved"


async def test_stopping_a_run_cancels_its_running_step(api: Api) -> None:
    world = await make_world(api, n_trials=1)
    run = await start_run(api, world, step_iterations=200, budget_per_pair=200)
    await labels_done(api, world, world.trial_ids[0])
    await run_until(
        api,
        world,
        run["id"],
        lambda r: bool(r["steps"]) and r["steps"][0]["job_status"] == "running",
        "a running step",
    )
    stopped = await api.client.post(
        f"{API}/personalization-runs/{run['id']}/stop", headers=world.clinician
    )
    assert stopped.status_code == 200, stopped.text
    run = await run_until(api, world, run["id"], step_done(1), "the cancelled step")
    assert run["steps"][0]["job_status"] == "cancelled"
    assert run["candidate"] is None
    assert run["end_reason"] == "stopped"


async def test_two_servers_and_two_sweeps_make_one_step(api: Api, settings: Settings) -> None:
    world = await make_world(api, n_trials=1)
    run = await start_run(api, world, step_iterations=3, budget_per_pair=20)
    async with serving(thread_pool(settings)) as other:  # a second server on the database
        with api.db() as s:  # done without waking either sweep: they race for it
            s.get_one(TrialRow, world.trial_ids[0]).labels_done_at = utcnow()
        made = await asyncio.gather(
            asyncio.to_thread(sweep_runs, api.app.state.sessions, api.app.state.job_queue),
            asyncio.to_thread(sweep_runs, other.app.state.sessions, other.app.state.job_queue),
        )
        run = await run_until(api, world, run["id"], step_done(1), "step 1")
    assert sum(len(m) for m in made) <= 1
    with api.db() as s:
        steps = s.scalars(select(PersonalizationStepRow.number)).all()
        jobs = s.scalar(select(func.count()).select_from(TuningJobRow))
    assert steps == [1]
    assert jobs == 1
    assert run["steps"][0]["job_status"] == "succeeded"


async def test_a_streamed_trial_steps_once_stopped_and_quiet(api: Api) -> None:
    """A device streams a trial, the observer labels it, the clinician stops it: after
    quiet_s without a label change (and no labels-done) the run's first step trains on it."""
    world = await make_world(api, n_trials=0)
    with api.db() as s:
        device, token = make_device(s)
        device_id = device.id
    visit = await api.client.post(
        f"{API}/sessions",
        json={"subject_id": world.subject_id, "device_id": device_id},
        headers=world.clinician,
    )
    assert visit.status_code == 201, visit.text
    streamed = World(**(vars(world) | {"session_id": visit.json()["id"]}))
    run = await start_run(api, streamed, step_iterations=3, budget_per_pair=20, quiet_s=0.5)
    trial = await api.client.post(
        f"{API}/sessions/{streamed.session_id}/trials", headers=world.clinician
    )
    assert trial.status_code == 201, trial.text
    trial_id = trial.json()["id"]
    walked = outlier_trials()[0]
    for seq, (start, stop) in enumerate(bounds(len(walked.time_s), 8)):
        sent = await api.client.put(
            f"{API}/device/trials/{trial_id}/chunks/{seq}",
            json=json_chunk(walked, start, stop),
            headers=bearer(token),
        )
        assert sent.status_code == 201, sent.text
    for label in gt_labels(walked):
        made = await api.client.post(
            f"{API}/trials/{trial_id}/labels", json=label, headers=world.observer
        )
        assert made.status_code == 201, made.text
    # Recording with every label in: no step (the trial is not stopped).
    assert sweep_runs(api.app.state.sessions, api.app.state.job_queue) == []
    stopped = await api.client.post(f"{API}/trials/{trial_id}/stop", headers=world.clinician)
    assert stopped.status_code == 200, stopped.text
    run = await run_until(api, streamed, run["id"], step_done(1), "the step after the quiet time")
    [one] = run["steps"]
    assert (one["trial_ids"], one["job_status"]) == ([trial_id], "succeeded"), one
    assert one["evaluations"] == {PAIR.value: 3}
