"""A real ``exotune serve`` for the benchmarks that measure the server over loopback."""

from __future__ import annotations

import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path

import httpx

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


@contextmanager
def running_server(
    data_dir: Path, env: Mapping[str, str], *, admin: tuple[str, str]
) -> Iterator[tuple[str, int]]:
    """``exotune serve`` with ``env`` on a free loopback port, after ``exotune users create``
    made the ``admin`` (email, password); yields (url, pid) once ``/readyz`` answers."""
    exe = exotune_command()
    environment = dict(env) | {"EXOTUNE_DATA_DIR": str(data_dir)}
    made = subprocess.run(
        [exe, "users", "create", "--email", admin[0], "--role", "admin"],
        input=admin[1] + "\n",
        text=True,
        env=environment,
        capture_output=True,
        timeout=120,
    )
    if made.returncode != 0:
        raise SystemExit(f"exotune users create failed:\n{made.stderr}")
    port = free_port()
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
