"""A personalization run survives a server restart, between steps and in the middle of one.

Two servers one after the other on one database (``serving`` twice): the second numbers its
next step after the stored ones, continues BO from the stored points, and resumes a step
job the first one shut down mid-run without evaluating a stored point again.
"""

from __future__ import annotations

import pytest

from exotune.server.settings import Settings

from .helpers import API, serving
from .personalization_world import (
    PAIR,
    labels_done,
    make_world,
    observations,
    run_until,
    start_run,
    step_done,
    thread_pool,
)

pytestmark = pytest.mark.anyio


async def test_a_restart_between_steps_keeps_the_run_and_its_history(settings: Settings) -> None:
    configured = thread_pool(settings)
    async with serving(configured) as first:
        world = await make_world(first, n_trials=2)
        t1, t2 = world.trial_ids
        run = await start_run(first, world, step_iterations=4, budget_per_pair=30)
        await labels_done(first, world, t1)
        run = await run_until(first, world, run["id"], step_done(1), "step 1")
        step1 = observations(first, run["steps"][0]["job_id"])
    async with serving(configured) as second:
        shown = await second.client.get(
            f"{API}/personalization-runs/{run['id']}", headers=world.observer
        )
        assert shown.json() == run  # nothing was lost or changed by the restart
        await labels_done(second, world, t2)
        run = await run_until(second, world, run["id"], step_done(2), "step 2")
        two = run["steps"][1]
        assert (two["number"], two["trial_ids"], two["job_status"]) == (2, [t1, t2], "succeeded")
        step2 = observations(second, two["job_id"])
    assert [tuple(o.x) for o in step2[: len(step1)]] == [tuple(o.x) for o in step1]
    n_earlier = sum(o.source == "earlier" for o in step2)
    assert n_earlier in (len(step1), len(step1) + 1)  # + the candidate when it is a new point
    assert two["evaluations"] == {PAIR.value: n_earlier + 4}


async def test_a_step_shut_down_mid_run_resumes_after_the_restart(settings: Settings) -> None:
    configured = thread_pool(settings)
    iterations = 40
    async with serving(configured) as first:
        world = await make_world(first, n_trials=2)
        t1, t2 = world.trial_ids
        run = await start_run(
            first, world, step_iterations=iterations, budget_per_pair=iterations + 10
        )
        await labels_done(first, world, t1)

        def mid_step(r: dict[str, object]) -> bool:
            steps = r["steps"]
            assert isinstance(steps, list)
            if not steps:
                return False
            assert steps[0]["job_status"] in ("queued", "running"), steps[0]
            return len(observations(first, steps[0]["job_id"])) >= 3

        run = await run_until(first, world, run["id"], mid_step, "three stored evaluations")
        job_id = run["steps"][0]["job_id"]
    kept = observations(first, job_id)
    assert 3 <= len(kept) < iterations
    async with serving(configured) as second:
        job = await second.client.get(f"{API}/tuning-jobs/{job_id}", headers=world.observer)
        assert job.json()["status"] in ("queued", "running", "succeeded")
        run = await run_until(second, world, run["id"], step_done(1), "the resumed step 1")
        assert run["steps"][0]["job_status"] == "succeeded", run["steps"][0]
        done = observations(second, job_id)
        assert len(done) == iterations
        assert [o.iteration for o in done] == list(range(1, iterations + 1))
        assert [(o.x, o.y) for o in done[: len(kept)]] == [(o.x, o.y) for o in kept]
        job = await second.client.get(f"{API}/tuning-jobs/{job_id}", headers=world.observer)
        notes = job.json()["result"]["notes"]
        assert any(f"resumed after {len(kept)} stored evaluation" in n for n in notes), notes
        await labels_done(second, world, t2)
        run = await run_until(second, world, run["id"], step_done(2), "step 2")
    assert [s["number"] for s in run["steps"]] == [1, 2]
    assert run["steps"][1]["job_status"] == "succeeded"
    assert run["steps"][1]["evaluations"][PAIR.value] == iterations + 10  # the budget's cap
    assert (run["status"], run["end_reason"]) == ("ended", "budget")
