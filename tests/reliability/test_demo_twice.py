"""``exotune serve --demo`` started twice at once on the same empty data directory.

The demo must be seeded once, both servers must start (the second says it was seeded
earlier, with the same accounts), and the data must hold one open session, as one --demo leaves.
"""

from __future__ import annotations

import signal
import sqlite3
import subprocess
import time
from pathlib import Path

import pytest

from api.test_live_server import EXOTUNE, READY_TIMEOUT_S, _env, _free_port
from exotune.server.settings import Settings

pytestmark = pytest.mark.serial  # two servers seeding, each a few CPU-seconds


def _started(log: Path) -> bool:
    return "Application startup complete." in log.read_text()


def test_two_demo_servers_at_once_seed_once(tmp_path: Path) -> None:
    data = tmp_path / "data"
    processes, logs = [], []
    for k in range(2):
        env = _env(Settings(data_dir=data), _free_port())
        logs.append(tmp_path / f"serve-{k}.log")
        with logs[-1].open("w") as out:
            processes.append(
                subprocess.Popen(
                    [EXOTUNE, "serve", "--demo"], env=env, stdout=out, stderr=subprocess.STDOUT
                )
            )
    try:
        deadline = time.monotonic() + READY_TIMEOUT_S
        while time.monotonic() < deadline and not all(
            p.poll() is not None or _started(log) for p, log in zip(processes, logs, strict=True)
        ):
            time.sleep(0.2)
        texts = [log.read_text() for log in logs]
        assert all(p.poll() is None for p in processes), "\n----\n".join(texts)
        assert all(_started(log) for log in logs), "\n----\n".join(texts)
    finally:
        for p in processes:
            p.send_signal(signal.SIGTERM)
        for p in processes:
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
    seeded = [t for t in texts if "seeded 4 simulated subjects" in t]
    earlier = [t for t in texts if "demo data seeded earlier" in t]
    assert (len(seeded), len(earlier)) == (1, 1), "\n----\n".join(texts)
    with sqlite3.connect(data / "exotune.db") as db:
        assert db.execute("SELECT count(*) FROM users").fetchone() == (3,)
        assert db.execute("SELECT count(*) FROM sessions WHERE ended_at IS NULL").fetchone() == (1,)
