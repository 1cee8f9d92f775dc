"""A real ``exotune serve`` for the benchmarks that measure the server over loopback."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from uuid import uuid4

import httpx
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

READY_TIMEOUT_S = 60.0


def free_port() -> int:
    """A TCP port that was free a moment ago on the loopback interface."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def exotune_command() -> str:
    """The ``exotune`` console script installed next to this Python."""
    exe = shutil.which("exotune", path=str(Path(sys.executable).parent))
    if exe is None:
        raise SystemExit("the exotune console script is not installed next to this Python")
    return exe


def create_admin(env: Mapping[str, str], admin: tuple[str, str]) -> None:
    """``exotune users create`` of the ``admin`` (email, password) on ``env``'s database."""
    made = subprocess.run(
        [exotune_command(), "users", "create", "--email", admin[0], "--role", "admin"],
        input=admin[1] + "\n",
        text=True,
        env=dict(env),
        capture_output=True,
        timeout=120,
    )
    if made.returncode != 0:
        raise SystemExit(f"exotune users create failed:\n{made.stderr}")


@contextmanager
def running_server(
    data_dir: Path, env: Mapping[str, str], *, admin: tuple[str, str], port: int | None = None
) -> Iterator[tuple[str, int]]:
    """``exotune serve`` with ``env`` on ``port`` (default: a free loopback port), after
    ``exotune users create`` made the ``admin`` (email, password); yields (url, pid) once
    ``/readyz`` answers."""
    exe = exotune_command()
    environment = dict(env) | {"EXOTUNE_DATA_DIR": str(data_dir)}
    create_admin(environment, admin)
    port = port or free_port()
    log_path = data_dir / "server.log"
    with open(log_path, "w", encoding="utf-8") as log:
        server = subprocess.Popen(
            [exe, "serve", "--port", str(port)], env=environment, stdout=log, stderr=log
        )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while True:
            try:
                if httpx.get(f"{url}/readyz", timeout=2.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if server.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"the server did not start:\n{log_path.read_text()}")
            time.sleep(0.1)
        yield url, server.pid
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
            server.wait()


ROOT = Path(__file__).resolve().parents[1]
TOPOLOGY = ROOT / "scripts" / "topology.py"


@contextmanager
def postgres_database(admin_url: str) -> Iterator[str]:
    """A new, empty PostgreSQL database on the server of ``admin_url``; dropped afterwards.

    ``admin_url`` is a libpq/SQLAlchemy URL of a database on that server one may connect to
    (``postgresql://postgres@127.0.0.1:5432/postgres``); yields the new database's URL.
    """
    url = make_url(admin_url.replace("postgresql://", "postgresql+psycopg://", 1))
    name = f"exotune_bench_{uuid4().hex[:10]}"
    admin = create_engine(url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield url.set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@contextmanager
def running_topology(
    data_dir: Path,
    env: Mapping[str, str],
    *,
    admin: tuple[str, str],
    scale: Mapping[str, int] | None = None,
) -> Iterator[tuple[str, dict[str, int]]]:
    """``scripts/topology.py`` (deploy/Procfile: db upgrade, api, worker) with ``env``.

    ``env`` is the whole environment of the processes (pass ``os.environ | {...}`` to keep
    HOME and the like); it names the database, Redis … (EXOTUNE_* variables) and may set
    API_WORKERS and WORKER_CONCURRENCY; ``scale`` starts several of a line (``{"worker": 2}``).
    Creates the ``admin`` once the topology is ready; yields (api url, {process name: pid}) — each
    pid leads a process group (uvicorn's master, Celery's main process).
    """
    bin_dir = str(Path(sys.executable).parent)
    environment = (
        dict(env)
        | {"EXOTUNE_DATA_DIR": str(data_dir), "PORT": str(free_port())}
        | {"PATH": bin_dir + os.pathsep + os.environ.get("PATH", "")}
    )
    words = [sys.executable, str(TOPOLOGY)]
    for name, count in (scale or {}).items():
        words += ["--scale", f"{name}={count}"]
    data_dir.mkdir(parents=True, exist_ok=True)
    log_path = data_dir / "topology.log"
    with open(log_path, "w", encoding="utf-8") as log:
        runner = subprocess.Popen(
            words, env=environment, stdout=subprocess.PIPE, stderr=log, text=True
        )
    try:
        assert runner.stdout is not None
        line = runner.stdout.readline()  # blocks until ready, or EOF when it failed
        if not line.startswith("topology ready "):
            runner.wait(timeout=60)
            raise SystemExit(f"the topology did not start:\n{log_path.read_text()[-5000:]}")
        ready = json.loads(line.removeprefix("topology ready "))
        create_admin(environment, admin)
        yield ready["api"], ready["pids"]
    finally:
        runner.terminate()
        try:
            runner.wait(timeout=90)
        except subprocess.TimeoutExpired:
            runner.kill()
            runner.wait()
