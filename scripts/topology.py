#!/usr/bin/env python3
"""Start exotune's production topology from the host's installed services (no containers).

Runs the processes of ``deploy/Procfile`` — the same commands as the services of
``docker-compose.yml`` — against the PostgreSQL, Redis and MQTT broker named
by the ``EXOTUNE_*`` variables of the environment or of ``--env-file``:

1. ``release`` (``exotune db upgrade``) runs to its end; a failure stops everything.
2. Every other line starts (``--scale worker=2`` starts two of it), each in a process
   group of its own, its output prefixed with its name (``api.1 | …``).
3. Each is waited for: ``api`` until ``/readyz`` answers 200, ``worker`` until Celery logs
   that it is ready. Then one line goes to stdout::

       topology ready {"api": "http://127.0.0.1:8000", "pids": {"api.1": 4711, ...}}

4. It runs until SIGINT or SIGTERM (then stops every process: SIGTERM, and SIGKILL after
   ``--grace`` seconds) or until one of the processes exits (then stops the others and exits
   with status 1).

    .venv/bin/python scripts/topology.py --env-file deploy/exotune.env --scale worker=2

The tests of the Celery path and the scale-out benchmarks start it this way.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[1]
PROCFILE = ROOT / "deploy" / "Procfile"
DEFAULTS = {"PORT": "8000", "API_WORKERS": "2", "WORKER_CONCURRENCY": "2"}
READY_TIMEOUT_S = 120.0
_LINE = re.compile(r"^([A-Za-z0-9_-]+):\s*(.+)$")
_VARIABLE = re.compile(r"\$(\w+)|\$\{(\w+)\}")


def read_procfile(path: Path) -> dict[str, str]:
    """The Procfile's ``name: command`` lines, in order (comments and blank lines skipped)."""
    entries: dict[str, str] = {}
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        match = _LINE.match(line.strip())
        if match is None:
            raise SystemExit(f"{path}:{number}: not a 'name: command' line: {line!r}")
        if match.group(1) in entries:
            raise SystemExit(f"{path}:{number}: {match.group(1)!r} appears twice")
        entries[match.group(1)] = match.group(2)
    return entries


def read_env_file(path: Path) -> dict[str, str]:
    """``KEY=VALUE`` lines (``#`` comments, optional quotes), as docker compose reads them."""
    values: dict[str, str] = {}
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        key, sep, value = line.partition("=")
        if not sep or not key.strip().isidentifier():
            raise SystemExit(f"{path}:{number}: not a KEY=VALUE line")
        value = value.strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]
        values[key.strip()] = value
    return values


def command_words(command: str, env: Mapping[str, str]) -> list[str]:
    """The command's words with ``$NAME``/``${NAME}`` replaced (no shell runs it)."""

    def value(match: re.Match[str]) -> str:
        name = match.group(1) or match.group(2)
        if name not in env:
            raise SystemExit(f"the Procfile uses ${name}, which is not set")
        return env[name]

    return [_VARIABLE.sub(value, word) for word in shlex.split(command)]


@dataclass
class Running:
    """One started process of the topology."""

    name: str  # "api.1"
    process: subprocess.Popen[str]
    ready: threading.Event


def _pump(running: Running, ready_marker: str | None) -> None:
    """Copy the process's output to ours, prefixed; set ``ready`` when the marker shows."""
    assert running.process.stdout is not None
    for line in running.process.stdout:
        if ready_marker is not None and ready_marker in line:
            running.ready.set()
        sys.stderr.write(f"{running.name:<9}| {line}")
        sys.stderr.flush()


def _start(name: str, words: list[str], env: Mapping[str, str]) -> Running:
    process = subprocess.Popen(
        words,
        env=dict(env),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        bufsize=1,
        start_new_session=True,  # its own process group: stopped with its children
    )
    running = Running(name, process, threading.Event())
    marker = " ready." if name.startswith("worker") else None  # Celery's "celery@host ready."
    threading.Thread(target=_pump, args=(running, marker), daemon=True).start()
    return running


def _wait_ready(running: list[Running], api_url: str, deadline: float) -> str | None:
    """None once every process is ready, else why not."""
    with httpx.Client(timeout=2.0) as client:
        for item in running:
            while True:
                if item.process.poll() is not None:
                    return f"{item.name} exited with status {item.process.returncode}"
                if item.name.startswith("api"):
                    try:
                        if client.get(f"{api_url}/readyz").status_code == 200:
                            break
                    except httpx.HTTPError:
                        pass
                elif item.ready.is_set() or not item.name.startswith("worker"):
                    break
                if time.monotonic() > deadline:
                    return f"{item.name} was not ready after {READY_TIMEOUT_S:g} s"
                time.sleep(0.1)
    return None


def _stop(running: list[Running], grace_s: float) -> None:
    """SIGTERM every process group; SIGKILL what is still there after ``grace_s``."""
    for item in running:
        if item.process.poll() is None:
            os.killpg(item.process.pid, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for item in running:
        try:
            item.process.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            sys.stderr.write(f"{item.name} did not stop within {grace_s:g} s: killed\n")
            os.killpg(item.process.pid, signal.SIGKILL)
            item.process.wait()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--procfile", type=Path, default=PROCFILE)
    parser.add_argument("--env-file", type=Path, help="KEY=VALUE lines added to the environment")
    parser.add_argument(
        "--scale", action="append", default=[], metavar="NAME=N", help="start N of a line"
    )
    parser.add_argument("--grace", type=float, default=30.0, help="seconds from SIGTERM to KILL")
    args = parser.parse_args()

    env = DEFAULTS | dict(os.environ)
    if args.env_file is not None:
        env |= read_env_file(args.env_file)
    metrics_dir = tempfile.mkdtemp(prefix="exotune-metrics-")  # empty at every start
    env.setdefault("METRICS_DIR", metrics_dir)
    entries = read_procfile(args.procfile)
    scale = dict.fromkeys(entries, 1)
    for item in args.scale:
        name, _, count = item.partition("=")
        if name not in entries or name == "release" or not count.isdigit():
            raise SystemExit(f"--scale {item!r}: expected NAME=N for a line of {args.procfile}")
        scale[name] = int(count)

    if "release" in entries:
        released = subprocess.run(  # its output with the others' (stdout: the ready line only)
            command_words(entries["release"], env), env=env, stdout=sys.stderr, check=False
        )
        if released.returncode != 0:
            sys.stderr.write(f"release failed with status {released.returncode}\n")
            return 1

    stopping = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stopping.set())
    running = [
        _start(f"{name}.{k}", command_words(command, env), env)
        for name, command in entries.items()
        if name != "release"
        for k in range(1, scale[name] + 1)
    ]
    api_url = f"http://127.0.0.1:{env['PORT']}"
    try:
        problem = _wait_ready(running, api_url, time.monotonic() + READY_TIMEOUT_S)
        if problem is not None:
            sys.stderr.write(f"topology not started: {problem}\n")
            return 1
        pids = {item.name: item.process.pid for item in running}
        print("topology ready " + json.dumps({"api": api_url, "pids": pids}), flush=True)
        while not stopping.wait(0.5):
            exited = [item for item in running if item.process.poll() is not None]
            if exited:
                for item in exited:
                    sys.stderr.write(f"{item.name} exited with status {item.process.returncode}\n")
                return 1
        return 0
    finally:
        _stop(running, args.grace)


if __name__ == "__main__":
    sys.exit(main())
