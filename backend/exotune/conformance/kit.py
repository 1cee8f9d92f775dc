"""One run of the kit: provision the files, serve, launch the device, run the script, report.

``--out DIR`` receives what a device is provisioned with — ``token`` (its bearer token),
``server-key.pem`` (the kit's public key, to pin), ``device.json`` (serial, model, URL and
the paths) — a fresh state directory ``device-state-*`` for it, and ``device.log`` (the
output of ``--device-cmd``).
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shlex
import signal
import subprocess
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from .app import KitServer
from .checks import Check, Status
from .documents import DocumentFactory
from .scenario import Scenario, Timing
from .wire import Wire

REPORT_FORMAT = "exotune.conformance-report/1"
PLACEHOLDERS = ("url", "token_file", "server_key", "serial", "exo", "state_dir", "out")


@dataclass(frozen=True)
class KitOptions:
    """What ``exotune device conformance`` is asked to do."""

    host: str
    port: int
    out: Path
    serial: str
    exo_model: str
    device_cmd: str | None = None
    public_url: str | None = None  # what the device is given; default http://HOST:PORT
    timing: Timing = field(default_factory=Timing)


@dataclass
class KitRun:
    """A finished run: the checks and everything the JSON report says."""

    checks: list[Check]
    report: dict[str, Any]

    @property
    def passed(self) -> bool:
        """True when every check passed."""
        return all(c.status is Status.PASS for c in self.checks)


def provision(out: Path, *, url: str, wire: Wire, factory: DocumentFactory) -> dict[str, str]:
    """Write the device's token, the kit's public key and ``device.json``; the placeholders."""
    out.mkdir(parents=True, exist_ok=True)
    token_file, key_file = out / "token", out / "server-key.pem"
    token_file.write_text(wire.token + "\n", encoding="utf-8")
    token_file.chmod(0o600)
    key_file.write_text(factory.public_pem(), encoding="ascii")
    state_dir = Path(tempfile.mkdtemp(prefix="device-state-", dir=out))
    values = {
        "url": url,
        "token_file": str(token_file),
        "server_key": str(key_file),
        "serial": factory.serial,
        "exo": factory.exo_model,
        "state_dir": str(state_dir),
        "out": str(out),
    }
    device = {"server_url": url, "exo_model": factory.exo_model, "key_id": factory.key_id} | {
        k: v for k, v in values.items() if k in ("token_file", "server_key", "serial", "state_dir")
    }
    (out / "device.json").write_text(json.dumps(device, indent=2) + "\n", encoding="utf-8")
    return values


def device_argv(command: str, values: dict[str, str]) -> list[str]:
    """``--device-cmd`` split like a shell would, then each word's placeholders filled."""
    return [word.format(**values) for word in shlex.split(command)]


class Device:
    """The device under test as a child process (its own process group), logged to a file."""

    def __init__(self, argv: list[str], log_path: Path) -> None:
        self.log = log_path.open("wb")
        try:
            self.proc = subprocess.Popen(
                argv, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True
            )
        except BaseException:
            self.log.close()
            raise

    def alive(self) -> bool:
        """True while the process runs."""
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 20.0) -> int:
        """SIGTERM its process group, SIGKILL after ``timeout_s``; its exit code."""
        if self.alive():
            self._signal_group(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self._signal_group(signal.SIGKILL)
                self.proc.wait()
        # What the device left running in its group (a shell's children, a worker) goes too.
        self._signal_group(signal.SIGKILL)
        self.log.close()
        return self.proc.returncode

    def _signal_group(self, signum: int) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(self.proc.pid, signum)


def _interrupted(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt("SIGTERM")


def _terminate_as_interrupt() -> Any:
    """SIGTERM unwinds like Ctrl-C (the ``finally`` stops the device and the server)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _interrupted)


def _restore_terminate(previous: Any) -> None:
    if previous is not None:
        signal.signal(signal.SIGTERM, previous)


def run_kit(options: KitOptions, *, say: Callable[[str], object]) -> KitRun:
    """Serve, launch the device (if asked), run the script, stop everything; the verdicts."""
    factory = DocumentFactory(options.serial, options.exo_model)
    wire = Wire(secrets.token_urlsafe(24), options.serial, factory.key.public_info())
    server = KitServer(wire, host=options.host, port=options.port).start()
    started = datetime.now(UTC)
    url = options.public_url or server.url
    device: Device | None = None
    exit_code: int | None = None
    t0 = time.monotonic()
    # From here on the server's thread (not a daemon) and the device's process group are
    # stopped whatever happens: a failed provisioning, an error, Ctrl-C or a SIGTERM.
    previous_term = _terminate_as_interrupt()
    try:
        values = provision(options.out, url=url, wire=wire, factory=factory)
        say(f"conformance server on {url} (key {factory.key_id}); files in {options.out}")
        if options.device_cmd is not None:
            argv = device_argv(options.device_cmd, values)
            device = Device(argv, options.out / "device.log")
            say(f"started the device: {shlex.join(argv)}")
        else:
            say("start the device now (its settings are in device.json)")
        scenario = Scenario(
            wire,
            factory,
            timing=options.timing,
            device_alive=device.alive if device is not None else lambda: True,
            say=say,
        )
        checks = scenario.run()
    finally:
        try:
            if device is not None:
                exit_code = device.stop()
        finally:
            server.stop()
            _restore_terminate(previous_term)
    report = {
        "format": REPORT_FORMAT,
        "started_at": started.isoformat().replace("+00:00", "Z"),
        "duration_s": round(time.monotonic() - t0, 3),
        "passed": all(c.status is Status.PASS for c in checks),
        "kit": {"url": url, "key_id": factory.key_id}
        | {k: values[k] for k in ("serial", "exo", "state_dir")},
        "device": {"command": options.device_cmd, "exit_code": exit_code},
        "observed": {
            "twin_requests": wire.polls,
            "reports": len(wire.reports),
            "reports_refused": wire.refused_reports[:20],
            "chunk_uploads": len(wire.uploads),
            "chunks_stored": len(wire.chunks),
        },
        "checks": [c.as_json() for c in checks],
    }
    return KitRun(checks, report)
