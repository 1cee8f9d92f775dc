"""The job-queue contract for Celery: jobs run in a separate ``exotune worker`` process.

The server (in-process, ``job_backend="celery"``) sends jobs through Redis; the worker,
started here as ``exotune worker`` with the same settings in its environment, shares
the test's database (a SQLite file or PostgreSQL). Every case checks what the local
pools promise (tests/api/test_job_queue.py): a job runs to its end and proposes exactly
one threshold set, however often its message arrives; a job whose worker is killed is
taken back by the server's sweep and finished by the next worker, resuming its BO
history; cancelling through the API stops a job running in another process.

Redis is required (not skipped) when EXOTUNE_REQUIRE_REDIS=1, which .ci/run sets. Each
test uses a Celery queue of its own, so parallel runs do not take each other's jobs.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import AsyncIterator, Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import redis
from sqlalchemy import func, select

from exotune.server.db.models import AuditEventRow, ThresholdSetRow
from exotune.server.jobs.celery_app import CeleryJobQueue
from exotune.server.settings import Settings

from .conftest import REQUIRE_REDIS
from .helpers import Api, serving
from .test_job_queue import FINISHED, _job, _mid_run, _until
from .test_live_server import _free_port
from .test_tuning_flow import _subject_with_trials

pytestmark = pytest.mark.anyio
EXOTUNE = Path(sys.executable).with_name("exotune")


@pytest.fixture
def celery_settings(settings: Settings, redis_url: str) -> Iterator[Settings]:
    """The test's settings on the Celery backend, with a queue of their own (removed after)."""
    queue = f"exotune-test-{uuid.uuid4().hex[:12]}"
    yield settings.model_copy(
        update={
            "job_backend": "celery",
            "redis_url": redis_url,
            "celery_queue": queue,
            # Heartbeats every second, a sweep every 2 s: a dead worker's job is back soon.
            "job_stale_s": 4.0,
            "celery_visibility_timeout_s": 2.0,
        }
    )
    _forget_queue(redis_url, queue)


def _forget_queue(redis_url: str, queue: str) -> None:
    """Remove the queue's keys, and the unacknowledged messages of killed workers, from Redis."""
    client = redis.Redis.from_url(redis_url)
    try:
        stale = list(client.scan_iter(match=f"*{queue}*"))  # the queue and its bindings
        if stale:
            client.delete(*stale)
        for tag, payload in client.hgetall("unacked").items():
            if queue.encode() in payload:
                client.hdel("unacked", tag)
                client.zrem("unacked_index", tag)
    finally:
        client.close()


@pytest.fixture
async def api(celery_settings: Settings) -> AsyncIterator[Api]:
    """The app sending its jobs to Celery (the worker is started by each test)."""
    async with serving(celery_settings) as running:
        yield running


def _worker_env(settings: Settings) -> dict[str, str]:
    """The environment that gives ``exotune worker`` the same settings as the test's server."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}
    env |= {
        "EXOTUNE_DATA_DIR": str(settings.data_dir),
        "EXOTUNE_ALLOW_SELF_APPROVAL": str(settings.allow_self_approval).lower(),
        "EXOTUNE_REDIS_URL": str(settings.redis_url),
        "EXOTUNE_CELERY_QUEUE": settings.celery_queue,
        "EXOTUNE_JOB_STALE_S": str(settings.job_stale_s),
        "EXOTUNE_CELERY_VISIBILITY_TIMEOUT_S": str(settings.celery_visibility_timeout_s),
    }
    if settings.database_url is not None:
        env["EXOTUNE_DATABASE_URL"] = settings.database_url
    return env


@pytest.fixture
def start_worker(
    celery_settings: Settings, tmp_path: Path
) -> Iterator[Callable[[], subprocess.Popen[bytes]]]:
    """Start ``exotune worker`` processes (ready when returned); all are killed at the end."""
    started: list[subprocess.Popen[bytes]] = []

    def start() -> subprocess.Popen[bytes]:
        log_path = tmp_path / f"worker-{len(started)}.log"
        with log_path.open("wb") as log:
            process = subprocess.Popen(
                [str(EXOTUNE), "worker", "--concurrency", "1", "--pool", "prefork"],
                env=_worker_env(celery_settings),
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,  # its own process group: killed with its pool
            )
        started.append(process)
        for _ in range(600):
            text = log_path.read_text(errors="replace")
            if " ready." in text:
                return process
            if process.poll() is not None:
                break
            time.sleep(0.1)
        raise AssertionError(f"exotune worker did not become ready:\n{text[-3000:]}")

    yield start
    for process in started:
        _kill(process)


def _kill(process: subprocess.Popen[bytes]) -> None:
    """SIGKILL the worker and its pool processes (no warm shutdown, no acknowledgement)."""
    if process.poll() is None:
        os.killpg(process.pid, signal.SIGKILL)
    process.wait(timeout=30)


async def _new_job(api: Api, headers: dict[str, str], subject_id: int, iterations: int) -> int:
    """A BO job created (and so submitted) through the API."""
    response = await api.client.post(
        f"/api/v1/subjects/{subject_id}/tuning-jobs",
        json={"method": "bo", "pair": "W-SD", "iterations": iterations},
        headers=headers,
    )
    assert response.status_code == 202, response.text
    return int(response.json()["id"])


def _proposed(api: Api, job_id: int) -> list[str]:
    with api.db() as s:
        rows = s.scalars(select(ThresholdSetRow).where(ThresholdSetRow.tuning_job_id == job_id))
        return [row.status for row in rows]


def _audit_count(api: Api, job_id: int, action: str) -> int:
    with api.db() as s:
        count = s.scalar(
            select(func.count())
            .select_from(AuditEventRow)
            .where(AuditEventRow.entity_type == "tuning_job", AuditEventRow.action == action)
            .where(AuditEventRow.entity_id == str(job_id))
        )
    return int(count or 0)


def _finished(job: object, _count: int) -> bool:
    return getattr(job, "status", None) in FINISHED


async def test_a_job_sent_through_the_api_runs_in_the_worker_once_however_often_it_arrives(
    api: Api, start_worker: Callable[[], subprocess.Popen[bytes]]
) -> None:
    headers, subject_id, _trials = await _subject_with_trials(api, n=2)
    job_id = await _new_job(api, headers, subject_id, iterations=6)  # sent once by the API
    queue = api.app.state.job_queue
    queue.submit(job_id)  # ... and twice more: a message delivered again must do nothing
    queue.submit(job_id)
    # One pool process taking one message at a time, in order: once the job sent last is
    # done, every copy of the first one has been delivered.
    last_id = await _new_job(api, headers, subject_id, iterations=2)
    start_worker()
    last = await _until(api, last_id, _finished, "finishing", timeout_s=120)
    job, count = _job(api, job_id)
    assert job.status == "succeeded", job.error
    assert last.status == "succeeded", last.error
    assert count == 6
    assert _proposed(api, job_id) == ["proposed"]
    assert _audit_count(api, job_id, "tuning_job.succeeded") == 1


async def test_a_killed_worker_s_job_is_finished_by_the_next_worker(
    api: Api, start_worker: Callable[[], subprocess.Popen[bytes]]
) -> None:
    headers, subject_id, _trials = await _subject_with_trials(api, n=2)
    first = start_worker()
    job_id = await _new_job(api, headers, subject_id, iterations=15)
    await _until(api, job_id, _mid_run, "two stored evaluations", timeout_s=120)
    _kill(first)
    kept = _job(api, job_id)[1]
    assert kept >= 2

    # The job's row still says running; its heartbeat stops, the server's sweep puts it
    # back in the queue and sends it again (the redelivered message finds it running).
    start_worker()
    job = await _until(api, job_id, _finished, "finishing", timeout_s=120)
    assert job.status == "succeeded", job.error
    assert job.result is not None
    assert job.result["evaluations"] == 15
    assert any("resumed after" in note for note in job.result["notes"])
    assert _job(api, job_id)[1] == 15
    assert _audit_count(api, job_id, "tuning_job.requeued") >= 1
    assert _proposed(api, job_id) == ["proposed"]
    assert _audit_count(api, job_id, "tuning_job.succeeded") == 1


async def test_cancelling_through_the_api_stops_a_job_in_the_worker(
    api: Api, start_worker: Callable[[], subprocess.Popen[bytes]]
) -> None:
    headers, subject_id, _trials = await _subject_with_trials(api, n=2)
    start_worker()
    job_id = await _new_job(api, headers, subject_id, iterations=40)
    await _until(api, job_id, _mid_run, "two stored evaluations", timeout_s=120)
    response = await api.client.post(f"/api/v1/tuning-jobs/{job_id}/cancel", headers=headers)
    assert response.status_code == 200, response.text
    assert response.json()["cancel_requested"] is True
    job = await _until(api, job_id, _finished, "stopping", timeout_s=120)
    assert job.status == "cancelled"
    assert _job(api, job_id)[1] < 40
    assert _proposed(api, job_id) == []  # a cancelled job proposes nothing


def test_the_celery_backend_needs_a_broker() -> None:
    with pytest.raises(ValueError, match="EXOTUNE_REDIS_URL"):
        Settings(job_backend="celery", redis_url=None, celery_broker_url=None)
    with pytest.raises(ValueError, match="redis://"):
        Settings(redis_url="http://127.0.0.1:6379")
    settings = Settings(job_backend="celery", redis_url="redis://127.0.0.1:6379/3")
    assert settings.effective_celery_broker_url == "redis://127.0.0.1:6379/3"
    assert settings.effective_celery_result_backend == "redis://127.0.0.1:6379/3"


def test_exotune_worker_refuses_bad_options_in_a_sentence() -> None:
    from typer.testing import CliRunner

    from exotune.cli import app

    result = CliRunner().invoke(app, ["worker", "--pool", "threads"])
    assert result.exit_code == 2
    assert "--pool must be prefork or solo" in result.output


@contextmanager
def _private_redis(port: int, tmp_path: Path) -> Iterator[str]:
    """A redis-server of this test's own on ``port`` (so the test may stop and restart it)."""
    binary = shutil.which("redis-server")
    if binary is None:
        message = "redis-server is not installed"
        if REQUIRE_REDIS:
            pytest.fail(message + " and EXOTUNE_REQUIRE_REDIS=1")
        pytest.skip(message)
    process = subprocess.Popen(
        [binary, "--port", str(port), "--bind", "127.0.0.1", "--save", "", "--appendonly", "no"],
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
    )
    url = f"redis://127.0.0.1:{port}/0"
    try:
        for _ in range(100):
            try:
                redis.Redis.from_url(url).ping()
                break
            except redis.ConnectionError:
                time.sleep(0.05)
        yield url
    finally:
        process.terminate()
        process.wait(timeout=10)


def test_a_job_the_broker_could_not_take_is_sent_once_it_is_back(tmp_path: Path) -> None:
    port = _free_port()
    settings = Settings(
        data_dir=tmp_path / "data",
        job_backend="celery",
        celery_broker_url=f"redis://127.0.0.1:{port}/0",
        celery_queue="exotune-outage-test",
    )
    queue = CeleryJobQueue(settings)
    try:
        queue.submit(7)  # no broker at all: the job stays queued, kept for later
        assert queue.check() is not None
        queue.resend_unsent()  # still down: kept again
        with _private_redis(port, tmp_path) as url:
            assert queue.check() is None
            assert redis.Redis.from_url(url).llen("exotune-outage-test") == 0
            queue.resend_unsent()
            waiting = redis.Redis.from_url(url).lrange("exotune-outage-test", 0, -1)
            assert len(waiting) == 1
            args, _kwargs, _embed = json.loads(base64.b64decode(json.loads(waiting[0])["body"]))
            assert args == [7]  # the job id, as a worker will read it
            queue.resend_unsent()  # sent once: nothing more goes out
            assert redis.Redis.from_url(url).llen("exotune-outage-test") == 1
    finally:
        queue.shutdown()
