"""The job-queue contract, for each local pool (process, thread) on SQLite and PostgreSQL.

Every queue must: run a submitted job to its end; stop a running job when the queue
shuts down and leave it queued with its BO history, so the next queue resumes it;
stop a running job when it is cancelled; and, in a process pool, fail a job whose
worker process dies (with a reason) while the queue goes on taking jobs.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import os
import signal
from collections.abc import AsyncIterator
from typing import Any

import pytest
from sqlalchemy import func, select

from exotune.server.db.base import utcnow
from exotune.server.db.models import (
    AuditEventRow,
    BoObservationRow,
    ThresholdSetRow,
    TuningJobRow,
    UserRow,
)
from exotune.server.jobs.queue import WORKER_DIED, LocalJobQueue
from exotune.server.schemas.jobs import TuningJobCreate
from exotune.server.services.jobs import create_job
from exotune.server.settings import Settings

from .helpers import Api, serving
from .test_tuning_flow import _subject_with_trials

pytestmark = pytest.mark.anyio
FINISHED = ("succeeded", "failed", "cancelled")


@pytest.fixture(params=["process", "thread"])
def pool(request: pytest.FixtureRequest) -> str:
    """The kind of local pool under test."""
    return str(request.param)


@pytest.fixture
async def api(settings: Settings) -> AsyncIterator[Api]:
    """The app (for setting up subjects and trials over HTTP); its own queue stays idle."""
    async with serving(settings) as running:
        yield running


def _new_job(api: Api, subject_id: int, **fields: Any) -> int:
    """A queued BO job of ``subject_id``, committed but submitted to no queue."""
    with api.db() as s:
        user = s.scalars(select(UserRow).where(UserRow.role == "clinician")).one()
        job_in = TuningJobCreate(method="bo", pair="W-SD", **fields)
        return create_job(s, subject_id=subject_id, job_in=job_in, user=user).id


def _job(api: Api, job_id: int) -> tuple[TuningJobRow, int]:
    """The job row and how many BO observations it stored."""
    with api.db() as s:
        job = s.get_one(TuningJobRow, job_id)
        s.expunge(job)
        count = s.scalar(
            select(func.count())
            .select_from(BoObservationRow)
            .where(BoObservationRow.job_id == job_id)
        )
    return job, int(count or 0)


async def _until(
    api: Api, job_id: int, done: Any, what: str, timeout_s: float = 60
) -> TuningJobRow:
    for _ in range(int(timeout_s / 0.05)):
        job, count = _job(api, job_id)
        if done(job, count):
            return job
        await asyncio.sleep(0.05)
    raise AssertionError(f"job {job_id}: {what} did not happen within {timeout_s} s")


def _mid_run(job: TuningJobRow, count: int) -> bool:
    assert job.status not in FINISHED, f"the job ended before the test could interrupt it: {job}"
    return job.status == "running" and count >= 2


async def test_a_submitted_job_runs_to_its_end(api: Api, settings: Settings, pool: str) -> None:
    _headers, subject_id, _trials = await _subject_with_trials(api, n=2)
    job_id = _new_job(api, subject_id, iterations=6)
    queue = LocalJobQueue(settings.model_copy(update={"job_pool": pool}))
    try:
        queue.submit(job_id)
        job = await _until(api, job_id, lambda j, _n: j.status in FINISHED, "finishing")
    finally:
        queue.shutdown()
    assert job.status == "succeeded", job.error
    assert _job(api, job_id)[1] == 6
    with api.db() as s:
        proposed = s.scalars(select(ThresholdSetRow).where(ThresholdSetRow.tuning_job_id == job_id))
        assert [row.status for row in proposed] == ["proposed"]


async def test_shutdown_requeues_a_running_job_and_the_next_queue_resumes_it(
    api: Api, settings: Settings, pool: str
) -> None:
    _headers, subject_id, _trials = await _subject_with_trials(api, n=2)
    job_id = _new_job(api, subject_id, iterations=15)
    configured = settings.model_copy(update={"job_pool": pool})
    first = LocalJobQueue(configured)
    first.submit(job_id)
    await _until(api, job_id, _mid_run, "two stored evaluations")
    await asyncio.to_thread(first.shutdown)
    job, kept = _job(api, job_id)
    assert job.status == "queued"
    assert "shut down" in (job.error or "")
    assert 2 <= kept < 15

    second = LocalJobQueue(configured)
    try:
        second.submit(job_id)
        job = await _until(api, job_id, lambda j, _n: j.status in FINISHED, "finishing")
    finally:
        second.shutdown()
    assert job.status == "succeeded", job.error
    assert job.result is not None
    assert job.result["evaluations"] == 15
    assert any(f"resumed after {kept} stored evaluation" in n for n in job.result["notes"])
    assert _job(api, job_id)[1] == 15  # the stored ones were not evaluated again


async def test_an_all_pairs_job_shut_down_in_its_second_pair_resumes_there(
    api: Api, settings: Settings, pool: str
) -> None:
    _headers, subject_id, _trials = await _subject_with_trials(api, n=2)
    per_pair = 8
    with api.db() as s:
        user = s.scalars(select(UserRow).where(UserRow.role == "clinician")).one()
        job_in = TuningJobCreate(method="bo", pair="all", iterations=per_pair)
        job_id = create_job(s, subject_id=subject_id, job_in=job_in, user=user).id
    configured = settings.model_copy(update={"job_pool": pool})
    first = LocalJobQueue(configured)
    first.submit(job_id)

    def in_second_pair(job: TuningJobRow, count: int) -> bool:
        assert job.status not in FINISHED, f"the job ended before it could be interrupted: {job}"
        return count >= per_pair + 1

    await _until(api, job_id, in_second_pair, "an evaluation of the second pair")
    await asyncio.to_thread(first.shutdown)
    job, kept = _job(api, job_id)
    assert job.status == "queued"
    assert per_pair < kept < 3 * per_pair

    second = LocalJobQueue(configured)
    try:
        second.submit(job_id)
        job = await _until(api, job_id, lambda j, _n: j.status in FINISHED, "finishing")
    finally:
        second.shutdown()
    assert job.status == "succeeded", job.error
    assert job.result is not None
    assert job.result["evaluations"] == 3 * per_pair
    notes = [r["notes"] for r in job.result["results"]]
    assert any(f"resumed after {per_pair} stored" in n for n in notes[0])
    assert any(f"resumed after {kept - per_pair} stored" in n for n in notes[1])
    assert _job(api, job_id)[1] == 3 * per_pair  # nothing stored was evaluated again
    with api.db() as s:
        proposed = s.scalar(
            select(func.count())
            .select_from(ThresholdSetRow)
            .where(ThresholdSetRow.tuning_job_id == job_id)
        )
    assert proposed == 1


async def test_cancelling_a_running_job_stops_it(api: Api, settings: Settings, pool: str) -> None:
    headers, subject_id, _trials = await _subject_with_trials(api, n=2)
    job_id = _new_job(api, subject_id, iterations=40)
    queue = LocalJobQueue(settings.model_copy(update={"job_pool": pool}))
    try:
        queue.submit(job_id)
        await _until(api, job_id, _mid_run, "two stored evaluations")
        response = await api.client.post(f"/api/v1/tuning-jobs/{job_id}/cancel", headers=headers)
        assert response.status_code == 200, response.text
        assert response.json()["status"] == "running"
        assert response.json()["cancel_requested"] is True
        job = await _until(api, job_id, lambda j, _n: j.status in FINISHED, "stopping")
    finally:
        queue.shutdown()
    assert job.status == "cancelled"
    assert _job(api, job_id)[1] < 40
    with api.db() as s:
        proposed = s.scalar(
            select(func.count())
            .select_from(ThresholdSetRow)
            .where(ThresholdSetRow.tuning_job_id == job_id)
        )
    assert proposed == 0  # a cancelled job proposes nothing


async def test_a_dead_worker_process_fails_its_job_and_the_queue_goes_on(
    api: Api, settings: Settings
) -> None:
    _headers, subject_id, _trials = await _subject_with_trials(api, n=2)
    doomed = _new_job(api, subject_id, iterations=40)
    queue = LocalJobQueue(settings.model_copy(update={"job_pool": "process"}))
    try:
        queue.submit(doomed)
        await _until(api, doomed, _mid_run, "two stored evaluations")
        workers = multiprocessing.active_children()
        assert workers, "the process pool has no worker process"
        for worker in workers:
            os.kill(worker.pid or 0, signal.SIGKILL)
        job = await _until(api, doomed, lambda j, _n: j.status in FINISHED, "failing")
        assert job.status == "failed"
        assert job.error == WORKER_DIED

        after = _new_job(api, subject_id, iterations=5)
        queue.submit(after)
        job = await _until(api, after, lambda j, _n: j.status in FINISHED, "finishing")
        assert job.status == "succeeded", job.error
    finally:
        queue.shutdown()


async def test_the_sweep_requeues_a_job_whose_heartbeat_stopped_without_a_restart(
    settings: Settings,
) -> None:
    # Heartbeats every 2 s, a sweep every 4 s: a live job keeps beating, a dead one is taken
    # back within seconds while the server keeps running. (A 2 s window was too tight for a
    # loaded CI machine: the live job's beat once lapsed and it was taken too.)
    quick = settings.model_copy(update={"job_stale_s": 8.0, "job_pool": "thread"})
    async with serving(quick) as api:
        headers, subject_id, _trials = await _subject_with_trials(api, n=2)
        live = await api.client.post(
            f"/api/v1/subjects/{subject_id}/tuning-jobs",
            json={"method": "bo", "pair": "W-SD", "iterations": 40},
            headers=headers,
        )
        assert live.status_code == 202, live.text
        with api.db() as s:
            dead = TuningJobRow(
                subject_id=subject_id,
                method="bo",
                pair="W-SD/SD-W",
                params={"iterations": 4, "seed": 0},
                status="running",
                started_at=utcnow(),
                heartbeat_at=utcnow(),  # fresh now; nobody will beat it again
            )
            s.add(dead)
            s.flush()
            dead_id = dead.id
        for job_id in (live.json()["id"], dead_id):
            job = await _until(api, job_id, lambda j, _n: j.status in FINISHED, "finishing")
            assert job.status == "succeeded", job.error
        with api.db() as s:
            requeued = s.scalars(
                select(AuditEventRow.entity_id).where(AuditEventRow.action == "tuning_job.requeued")
            ).all()
    assert [int(i) for i in requeued] == [dead_id]  # the live job was never taken for dead
