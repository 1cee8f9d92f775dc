"""The production topology on this host's services: ``scripts/topology.py`` runs deploy/Procfile.

``exotune db upgrade``, then the API as uvicorn with two worker processes, and two
``exotune worker`` Celery processes, on the machine's PostgreSQL, Redis and Mosquitto — the
processes of docker-compose.yml without containers. The full path of the
server issue runs through it: its tuning job goes through Redis to a worker process, and
the API runs as two processes (which one answers a connection is the kernel's choice;
tests/api/test_redis_fanout.py shows events crossing them). Then SIGTERM stops everything
cleanly; and a topology whose process fails does not pretend to be up.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import uuid
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from exotune.server.settings import Settings

from .conftest import empty_postgres
from .test_celery_jobs import _forget_queue
from .test_live_server import _cli, _env, _free_port, create_admin, walk_the_full_path

ROOT = Path(__file__).resolve().parents[2]
TOPOLOGY = ROOT / "scripts" / "topology.py"
READY_S = 120.0


@contextmanager
def topology(
    env: Mapping[str, str], log: Path, *args: str
) -> Iterator[tuple[subprocess.Popen[str], dict[str, Any]]]:
    """``scripts/topology.py ARGS`` until its ready line; yields the runner and that line."""
    with log.open("w") as err:
        runner = subprocess.Popen(
            [sys.executable, str(TOPOLOGY), *args],
            env=dict(env),
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
        )
    try:
        assert runner.stdout is not None
        readable, _, _ = select.select([runner.stdout], [], [], READY_S)
        line = runner.stdout.readline() if readable else ""
        assert line.startswith("topology ready "), f"not ready ({line!r}):\n{log.read_text()}"
        yield runner, json.loads(line.removeprefix("topology ready "))
    finally:
        if runner.poll() is None:
            runner.send_signal(signal.SIGTERM)
            try:
                runner.wait(timeout=90)
            except subprocess.TimeoutExpired:
                runner.kill()
                runner.wait()


@pytest.fixture
def topology_env(postgres_url: str, redis_url: str, tmp_path: Path) -> Iterator[dict[str, str]]:
    """EXOTUNE_* for the topology: PostgreSQL, Celery on a queue of its own, Redis, the broker."""
    queue = f"exotune-test-{uuid.uuid4().hex[:12]}"
    settings = Settings(data_dir=tmp_path / "data", database_url=empty_postgres(postgres_url))
    port = _free_port()
    env = _env(settings, port) | {
        "PATH": str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", ""),
        "PORT": str(port),
        "API_WORKERS": "2",
        "WORKER_CONCURRENCY": "1",
        "EXOTUNE_JOB_BACKEND": "celery",
        "EXOTUNE_REDIS_URL": redis_url,
        "EXOTUNE_CELERY_QUEUE": queue,
        "EXOTUNE_MQTT_URL": os.environ.get("EXOTUNE_TEST_MQTT_URL", "mqtt://127.0.0.1:1883"),
        "EXOTUNE_LOG_FORMAT": "json",
    }
    yield env
    _forget_queue(redis_url, queue)


def test_the_full_path_runs_on_the_topology_with_jobs_on_celery_workers(
    topology_env: dict[str, str], tmp_path: Path
) -> None:
    log = tmp_path / "topology.log"
    with topology(topology_env, log, "--scale", "worker=2") as (runner, ready):
        assert set(ready["pids"]) == {"api.1", "worker.1", "worker.2"}
        create_admin(topology_env)
        with httpx.Client(base_url=ready["api"], timeout=30) as client:
            readiness = client.get("/readyz").json()
            assert readiness["status"] == "ok", readiness
            walk_the_full_path(client)
            metrics = client.get("/metrics").text  # both API processes' counts, added up
            assert "exotune_http_requests_total{" in metrics
        output = log.read_text()
        # The job ran in a Celery worker process, not in the API's.
        assert "Task exotune.run_tuning_job[" in output
        assert "succeeded in" in output
        started = {
            json.loads(line.split("| ", 1)[1])["pid"]
            for line in output.splitlines()
            if line.startswith("api.1") and "Started server process" in line
        }
        assert len(started) == 2, "uvicorn runs two API processes"
        runner.send_signal(signal.SIGTERM)
        assert runner.wait(timeout=90) == 0, log.read_text()[-3000:]
    output = log.read_text()
    assert output.count("Application shutdown complete.") == 2  # each API process
    assert output.count("Warm shutdown") == 2  # each Celery worker
    verified = _cli(topology_env, "audit", "verify")
    assert verified.returncode == 0, verified.stderr


def test_a_topology_whose_process_fails_does_not_start(
    topology_env: dict[str, str], tmp_path: Path
) -> None:
    procfile = tmp_path / "Procfile"
    procfile.write_text(
        "release: exotune db upgrade\n"
        "api: uvicorn exotune.server.app:create_app --factory --port $PORT\n"
        "worker: exotune worker --pool nonsense\n"
    )
    log = tmp_path / "topology.log"
    with log.open("w") as err:
        code = subprocess.run(
            [sys.executable, str(TOPOLOGY), "--procfile", str(procfile)],
            env=topology_env,
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            timeout=180,
        )
    assert code.returncode == 1
    assert "topology ready" not in code.stdout
    assert "topology not started: worker.1 exited with status 2" in log.read_text()

    procfile.write_text("release: exotune db downgrade-to-nowhere\napi: sleep 60\n")
    failed = subprocess.run(
        [sys.executable, str(TOPOLOGY), "--procfile", str(procfile)],
        env=topology_env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert failed.returncode == 1
    assert "release failed with status 2" in failed.stderr


def _run_procfile(procfile: Path, text: str) -> subprocess.CompletedProcess[str]:
    """The runner on a Procfile holding ``text`` (no topology can start from these)."""
    procfile.write_text(text)
    env = {k: v for k, v in os.environ.items() if k != "NOT_SET_ANYWHERE"}
    return subprocess.run(
        [sys.executable, str(TOPOLOGY), "--procfile", str(procfile)],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
    )


def test_the_runner_refuses_a_procfile_it_cannot_read(tmp_path: Path) -> None:
    refused = _run_procfile(tmp_path / "Procfile", "api uvicorn without a colon\n")
    assert refused.returncode == 1
    assert "not a 'name: command' line" in refused.stderr
    refused = _run_procfile(tmp_path / "Procfile", "api: uvicorn --port $NOT_SET_ANYWHERE\n")
    assert refused.returncode == 1
    assert "the Procfile uses $NOT_SET_ANYWHERE, which is not set" in refused.stderr
