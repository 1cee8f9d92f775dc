"""Request ids, JSON log lines without secrets, and /metrics counters (SQLite and PostgreSQL)."""

from __future__ import annotations

import io
import json
import logging
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from prometheus_client.parser import text_string_to_metric_families
from starlette.concurrency import run_in_threadpool
from starlette.types import Receive, Scope, Send

from exotune.server.db.base import utcnow
from exotune.server.db.models import TuningJobRow
from exotune.server.observability import (
    JsonFormatter,
    RequestObservabilityMiddleware,
    configure_logging,
    json_handler,
    uvicorn_log_options,
)
from exotune.server.settings import Settings

from .factories import PASSWORD, make_device, make_recording_trial, make_subject, make_user
from .helpers import API, Api, bearer, serving

pytestmark = pytest.mark.anyio

CHUNK_ROUTE = f"{API}/device/trials/{{trial_id}}/chunks/{{seq}}"


@pytest.fixture
def log_lines() -> Iterator[io.StringIO]:
    """What the ``exotune`` loggers write at INFO, as JSON lines, while the test runs."""
    stream = io.StringIO()
    handler = json_handler(stream)
    logger = logging.getLogger("exotune")
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    try:
        yield stream
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)


def _parsed(stream: io.StringIO) -> list[dict[str, Any]]:
    return [json.loads(line) for line in stream.getvalue().splitlines()]


def _samples(text: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """Every sample of an exposition by (name, sorted labels)."""
    return {
        (sample.name, tuple(sorted(sample.labels.items()))): sample.value
        for family in text_string_to_metric_families(text)
        for sample in family.samples
    }


async def _scrape(api: Api) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    response = await api.client.get("/metrics")
    assert response.status_code == 200, response.text
    assert response.headers["content-type"].startswith("text/plain")
    return _samples(response.text)


async def test_request_id_is_echoed_or_generated(api: Api) -> None:
    given = await api.client.get("/healthz", headers={"X-Request-ID": "edge-7f3a.42:1"})
    assert given.headers["X-Request-ID"] == "edge-7f3a.42:1"
    fresh = (await api.client.get("/healthz")).headers["X-Request-ID"]
    assert re.fullmatch(r"[0-9a-f]{32}", fresh)
    assert (await api.client.get("/healthz")).headers["X-Request-ID"] != fresh
    for insane in ("two words", "x" * 200, "someone@clinic.example", "-leading-dash"):
        answered = await api.client.get("/healthz", headers={"X-Request-ID": insane})
        assert re.fullmatch(r"[0-9a-f]{32}", answered.headers["X-Request-ID"]), insane


async def test_json_lines_carry_ids_and_templates_but_no_secrets(
    api: Api, log_lines: io.StringIO
) -> None:
    email = "obs.login@clinic.example"
    with api.db() as s:
        user = make_user(s, role="observer", email=email)
        device, device_token = make_device(s)
        trial_id = make_recording_trial(s, device=device, user=user).id
    login = await api.client.post(
        f"{API}/auth/token",
        data={"username": email, "password": PASSWORD},
        headers={"X-Request-ID": "login-1"},
    )
    assert login.status_code == 200, login.text
    user_token = login.json()["access_token"]
    chunk = {"t0": 0.0, "sample_rate_hz": 100.0, "thigh_angle_deg": [1.0] * 4, "grf": [0.5] * 4}
    upload = await api.client.put(
        f"{API}/device/trials/{trial_id}/chunks/0", json=chunk, headers=bearer(device_token)
    )
    assert upload.status_code == 201, upload.text
    query = await api.client.get(
        f"{API}/trials/{trial_id}?access_token=qs-secret-123", headers=bearer(user_token)
    )
    assert query.status_code == 200

    lines = _parsed(log_lines)
    access = {line["request_id"]: line for line in lines if line["logger"] == "exotune.access"}
    assert access["login-1"] | {"time": "", "duration_ms": 0} == {
        "time": "",
        "level": "INFO",
        "logger": "exotune.access",
        "pid": os.getpid(),  # which process, when several share a log
        "message": access["login-1"]["message"],
        "request_id": "login-1",
        "method": "POST",
        "route": f"{API}/auth/token",
        "status": 200,
        "duration_ms": 0,
    }
    stored = access[upload.headers["X-Request-ID"]]
    assert (stored["method"], stored["route"], stored["status"]) == ("PUT", CHUNK_ROUTE, 201)
    assert stored["duration_ms"] >= 0
    assert stored["message"].startswith(f"PUT {CHUNK_ROUTE} 201 ")
    read = access[query.headers["X-Request-ID"]]
    assert read["route"] == f"{API}/trials/{{trial_id}}"
    text = log_lines.getvalue()
    for secret in (email, PASSWORD, user_token, device_token, "qs-secret-123", "access_token="):
        assert secret not in text
    assert f"/trials/{trial_id}/" not in text  # raw paths (ids) never, only templates


async def test_records_inside_a_request_carry_its_id(log_lines: io.StringIO) -> None:
    def in_a_thread() -> None:
        logging.getLogger("exotune.test").info("in a worker thread")

    async def app(scope: Scope, _receive: Receive, send: Send) -> None:
        logging.getLogger("exotune.test").warning("inside %s", scope["path"].count("/"))
        await run_in_threadpool(in_a_thread)  # as sync routes and chunk uploads run
        await send({"type": "http.response.start", "status": 204, "headers": []})
        await send({"type": "http.response.body", "body": b""})

    wrapped = RequestObservabilityMiddleware(app)
    transport = httpx.ASGITransport(app=wrapped)
    async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
        response = await client.get("/a/b", headers={"X-Request-ID": "req-in-1"})
    assert response.status_code == 204
    assert response.headers["X-Request-ID"] == "req-in-1"
    inside, threaded, line = _parsed(log_lines)
    assert (threaded["message"], threaded["request_id"]) == ("in a worker thread", "req-in-1")
    assert inside["logger"] == "exotune.test"
    assert inside["level"] == "WARNING"
    assert (inside["request_id"], inside["method"], inside["route"]) == (
        "req-in-1",
        "GET",
        "unmatched",
    )
    assert (line["status"], line["route"]) == (204, "unmatched")
    logging.getLogger("exotune.test").warning("outside")
    assert "request_id" not in _parsed(log_lines)[-1]


async def test_metrics_count_requests_samples_jobs_and_devices(api: Api) -> None:
    before = await _scrape(api)
    assert before[("exotune_metrics_database_up", ())] == 1.0
    assert before[("exotune_tuning_jobs", (("status", "queued"),))] == 0.0
    assert before[("exotune_ingested_samples_total", ())] == 0.0

    with api.db() as s:
        user = make_user(s, role="observer")
        device, token = make_device(s)
        trial_id = make_recording_trial(s, device=device, user=user).id
        subject_id = make_subject(s).id
        now = utcnow()
        s.add(TuningJobRow(subject_id=subject_id, method="bo", pair="LW-SA", status="queued"))
        s.add(
            TuningJobRow(
                subject_id=subject_id,
                method="sba",
                pair="LW-SA",
                status="succeeded",
                started_at=now - timedelta(seconds=45),
                finished_at=now,
            )
        )
    n_samples = 7
    chunk = {
        "t0": 0.0,
        "sample_rate_hz": 100.0,
        "thigh_angle_deg": [float(i) for i in range(n_samples)],
        "grf": [1.0] * n_samples,
    }
    url = f"{API}/device/trials/{trial_id}/chunks/0"
    assert (await api.client.put(url, json=chunk, headers=bearer(token))).status_code == 201
    assert (await api.client.put(url, json=chunk, headers=bearer(token))).status_code == 200
    assert (await api.client.get(f"{API}/no/such/thing/42")).status_code == 404

    after = await _scrape(api)
    put = (("method", "PUT"), ("route", CHUNK_ROUTE))
    assert after[("exotune_http_requests_total", (*put, ("status", "201")))] == 1.0
    assert after[("exotune_http_requests_total", (*put, ("status", "200")))] == 1.0
    unmatched = (("method", "GET"), ("route", "unmatched"), ("status", "404"))
    assert after[("exotune_http_requests_total", unmatched)] == 1.0
    assert after[("exotune_http_request_duration_seconds_count", (("route", CHUNK_ROUTE),))] == 2
    metrics = (("method", "GET"), ("route", "/metrics"), ("status", "200"))
    assert after[("exotune_http_requests_total", metrics)] == 1.0  # the first scrape
    assert after[("exotune_ingested_samples_total", ())] == n_samples  # the re-send not counted
    assert after[("exotune_ingested_chunks_total", ())] == 1.0
    assert after[("exotune_tuning_jobs", (("status", "queued"),))] == 1.0
    assert after[("exotune_tuning_jobs", (("status", "succeeded"),))] == 1.0
    sba = (("method", "sba"),)
    assert after[("exotune_tuning_job_duration_seconds_count", sba)] == 1.0
    assert after[("exotune_tuning_job_duration_seconds_sum", sba)] == pytest.approx(45, abs=0.01)
    bucket = "exotune_tuning_job_duration_seconds_bucket"
    assert after[(bucket, (("le", "30.0"), *sba))] == 0.0
    assert after[(bucket, (("le", "60.0"), *sba))] == 1.0
    assert ("exotune_tuning_job_duration_seconds_count", (("method", "bo"),)) not in after
    assert after[("exotune_devices_online", ())] == 1.0  # the uploading device was seen


async def test_metrics_can_be_switched_off(settings: Settings) -> None:
    async with serving(settings.model_copy(update={"metrics_enabled": False})) as api:
        response = await api.client.get("/metrics")
        assert response.status_code == 404
        assert "request_id" not in response.text
        assert response.headers["X-Request-ID"]


MULTIPROCESS_SCRIPT = """
import os, sys
from sqlalchemy import create_engine
from exotune.server.metrics import MULTIPROCESS, Metrics
assert MULTIPROCESS
metrics = Metrics(create_engine("sqlite://"))  # no schema: the database part reports down
children = []
for _ in range(2):
    pid = os.fork()
    if pid == 0:
        metrics.observe_request(method="GET", route="/healthz", status=200, duration_s=0.01)
        metrics.chunk_stored(5)
        os._exit(0)
    children.append(pid)
for pid in children:
    os.waitpid(pid, 0)
metrics.chunk_stored(5)
sys.stdout.write(metrics.exposition().decode())
"""


def test_multiprocess_mode_adds_up_every_process(tmp_path: Path) -> None:
    env = os.environ | {"PROMETHEUS_MULTIPROC_DIR": str(tmp_path)}
    done = subprocess.run(
        [sys.executable, "-c", MULTIPROCESS_SCRIPT],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    samples = _samples(done.stdout)
    healthz = (("method", "GET"), ("route", "/healthz"), ("status", "200"))
    assert samples[("exotune_http_requests_total", healthz)] == 2.0
    assert samples[("exotune_http_request_duration_seconds_count", (("route", "/healthz"),))] == 2
    assert samples[("exotune_ingested_samples_total", ())] == 15.0
    assert samples[("exotune_ingested_chunks_total", ())] == 3.0
    assert samples[("exotune_metrics_database_up", ())] == 0.0


def test_json_log_format_takes_over_the_process_logging() -> None:
    root, access = logging.getLogger(), logging.getLogger("uvicorn.access")
    saved = (list(root.handlers), root.level, list(access.handlers), access.propagate)
    try:
        configure_logging("text")  # uvicorn's own logging stays
        assert root.handlers == saved[0]
        configure_logging("json")
        configure_logging("json")  # twice (serve, then create_app): still one handler
        (handler,) = root.handlers
        assert isinstance(handler.formatter, JsonFormatter)
        assert access.disabled
        assert logging.getLogger("uvicorn.error").propagate
        assert uvicorn_log_options("json") == {"log_config": None, "access_log": False}
        assert uvicorn_log_options("text") == {}
    finally:
        root.handlers[:] = saved[0]
        root.setLevel(saved[1])
        access.handlers[:] = saved[2]
        access.propagate, access.disabled = saved[3], False


async def test_a_304_is_counted_but_not_logged_at_info(api: Api, log_lines: io.StringIO) -> None:
    # A fleet's polls of unchanged twins would be most of the log, and a fifth of their cost.
    with api.db() as s:
        device, token = make_device(s)
    state = f"{API}/device/state"
    first = await api.client.get(state, headers=bearer(token))
    assert first.status_code == 200
    held = bearer(token) | {"If-None-Match": first.headers["ETag"]}
    for _ in range(3):
        assert (await api.client.get(state, headers=held)).status_code == 304
    access = [line for line in _parsed(log_lines) if line["logger"] == "exotune.access"]
    assert [line["status"] for line in access if line["route"] == state] == [200]
    counted = await _scrape(api)
    polls = (("method", "GET"), ("route", state))
    assert counted[("exotune_http_requests_total", (*polls, ("status", "304")))] == 3.0
    assert counted[("exotune_http_requests_total", (*polls, ("status", "200")))] == 1.0
