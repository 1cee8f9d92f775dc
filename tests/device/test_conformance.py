"""The conformance kit (docs/device-channel.md, section 7), run as a device engineer runs it.

``exotune device conformance`` in its own process, launching the device under test with
``--device-cmd``: our own client (``exotune device run --source sim:typical``, real time)
must pass every check; a deliberately broken device (broken_device.py: applies every
document unverified, never re-sends a chunk) must fail the refusals and the re-sends — so
the kit can fail. Real sockets and processes throughout; the simulator stands in for the
sensors.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from typer.testing import CliRunner

from api.test_live_server import EXOTUNE
from exotune.cli import app
from exotune.conformance.checks import TITLES
from exotune.conformance.documents import DocumentFactory
from exotune.device import document
from exotune.device.state import public_key_pem

BROKEN_DEVICE = Path(__file__).with_name("broken_device.py")
OUR_CLIENT = (
    f"{EXOTUNE} device run --server {{url}} --token-file {{token_file}} --spool {{state_dir}} "
    "--serial {serial} --exo {exo} --server-key {server_key} --source sim:typical "
    "--status-every-s 0"
)


def _conformance(
    out: Path, device_cmd: str | None, *options: str
) -> tuple[int, dict[str, Any], str]:
    """Run the kit; its exit code, JSON report and stdout (the table)."""
    report = out / "report.json"
    command = [EXOTUNE, "device", "conformance", "--out", str(out), "--report-json", str(report)]
    if device_cmd is not None:
        command += ["--device-cmd", device_cmd]
    run = subprocess.run(
        [*command, *options], capture_output=True, text=True, timeout=240, check=False
    )
    assert report.exists(), run.stderr
    return run.returncode, json.loads(report.read_text(encoding="utf-8")), run.stdout


def _statuses(report: dict[str, Any]) -> dict[str, str]:
    return {c["id"]: c["status"] for c in report["checks"]}


def test_our_device_client_passes_every_check(tmp_path: Path) -> None:
    started = time.monotonic()
    code, report, table = _conformance(tmp_path / "kit", OUR_CLIENT, "--timeout-s", "30")
    failing = [c for c in report["checks"] if c["status"] != "PASS"]
    device_log = (tmp_path / "kit" / "device.log").read_text(encoding="utf-8", errors="replace")
    assert failing == [], (failing, device_log[-3000:])
    assert code == 0
    assert report["passed"] is True
    assert set(_statuses(report)) == set(TITLES)
    assert "10 of 10 checks passed" in table
    checks = {c["id"]: c for c in report["checks"]}
    # what each verdict rests on, as seen on the wire
    assert checks["C8"]["details"]["faults"] == {
        "3": "503 with Retry-After",
        "7": "connection dropped before the answer",
    }
    switches = checks["C7"]["details"]["switches"]
    assert len(switches) == 5
    assert {s["last_sample_before"]["fsm_mode"] for s in switches} <= {"walk", "sit"}
    assert len(checks["C3"]["details"]["rejections"]) == 2
    assert len(checks["C5"]["details"]["rejections"]) == 4  # Ω, detector, THR band, hysteresis
    assert "single-trial" in checks["C10"]["details"]["rejections"][0]["reported"]["reason"]
    assert report["device"]["exit_code"] == 0  # stopped cleanly by SIGTERM
    files = {p.name for p in (tmp_path / "kit").iterdir()}
    assert {"token", "server-key.pem", "device.json", "device.log"} <= files
    print(f"conformance run of our client: {time.monotonic() - started:.1f} s")  # noqa: T201


def test_a_device_that_verifies_nothing_and_never_resends_fails(tmp_path: Path) -> None:
    device_cmd = f"{sys.executable} {BROKEN_DEVICE} {{url}} {{token_file}}"
    code, report, table = _conformance(tmp_path / "kit", device_cmd, "--timeout-s", "10")
    statuses = _statuses(report)
    assert code == 1
    assert report["passed"] is False
    assert statuses["C1"] == "PASS"  # it applies a valid document and hashes it correctly
    for check_id in ("C2", "C3", "C4", "C5", "C6", "C7", "C8", "C9", "C10"):
        assert statuses[check_id] == "FAIL", (check_id, report["checks"])
    reasons = {c["id"]: c["reason"] for c in report["checks"]}
    assert "the device reported it applied" in reasons["C2"]
    assert "never re-sent" in reasons["C8"]
    assert "walk in swing" in reasons["C7"]
    assert "no valid document the kit served" in reasons["C9"]
    assert "FAIL" in table


def test_a_device_pinned_to_another_key_refuses_everything_and_passes_nothing(
    tmp_path: Path,
) -> None:
    """Our own client, misprovisioned: refusing every document passes none of C1–C7, C9, C10."""
    other = tmp_path / "other-key.pem"
    other.write_bytes(public_key_pem(Ed25519PrivateKey.generate().public_key()))
    device_cmd = OUR_CLIENT.replace("{server_key}", str(other))
    code, report, _table = _conformance(tmp_path / "kit", device_cmd, "--timeout-s", "5")
    statuses = _statuses(report)
    assert code == 1
    assert statuses.pop("C8") == "PASS"  # its uploads are right: each check stands alone
    assert set(statuses.values()) == {"FAIL"}, report["checks"]
    reasons = {c["id"]: c["reason"] for c in report["checks"]}
    assert "the valid v1 was rejected" in reasons["C1"]
    assert "not with this device's pinned server key" in reasons["C1"]
    for check_id in ("C2", "C3", "C5", "C6", "C10"):
        assert "did not apply the valid v1 (C1) either" in reasons[check_id]


def test_a_device_that_refuses_everything_after_v1_passes_no_refusal_check(
    tmp_path: Path,
) -> None:
    """Refusals prove nothing from a device that also refused the valid v10 (C4); and each of
    its rejections is told apart by its version, although they read alike otherwise."""
    device_cmd = f"{sys.executable} {BROKEN_DEVICE} {{url}} {{token_file}} --stubborn"
    code, report, _table = _conformance(tmp_path / "kit", device_cmd, "--timeout-s", "5")
    statuses = _statuses(report)
    assert code == 1
    assert statuses["C1"] == "PASS"
    reasons = {c["id"]: c["reason"] for c in report["checks"]}
    assert "the valid v10 was rejected" in reasons["C4"]
    for check_id in ("C2", "C3", "C5", "C6", "C10"):
        assert statuses[check_id] == "FAIL", (check_id, report["checks"])
        assert "did not apply the valid v10 (C4) either" in reasons[check_id]
    rejections = {c["id"]: c["details"].get("rejections", []) for c in report["checks"]}
    assert len(rejections["C3"]) == 2  # both seen, not one and a timeout
    assert len(rejections["C5"]) >= 2


def test_a_device_that_never_reports_fails_every_check_without_waiting_for_each(
    tmp_path: Path,
) -> None:
    device_cmd = f"{sys.executable} {BROKEN_DEVICE} {{url}} {{token_file}} --mute"
    started = time.monotonic()
    code, report, _table = _conformance(tmp_path / "kit", device_cmd, "--timeout-s", "3")
    assert code == 1
    reasons = {c["id"]: c["reason"] for c in report["checks"]}
    assert reasons.pop("C1") == "no report applied the valid v1 within the time allowed"
    assert set(reasons.values()) == {
        "the device never reported (POST /api/v1/device/state/reported)"
    }
    assert report["observed"]["twin_requests"] >= 1
    assert time.monotonic() - started < 30  # one wait of 3 s, not one per check


def test_no_device_fails_every_check_and_exits_1(tmp_path: Path) -> None:
    code, report, _table = _conformance(tmp_path / "kit", None, "--start-timeout-s", "1")
    assert code == 1
    assert set(_statuses(report).values()) == {"FAIL"}
    token = (tmp_path / "kit" / "token").read_text(encoding="utf-8").strip()
    assert len(token) >= 20
    device = json.loads((tmp_path / "kit" / "device.json").read_text(encoding="utf-8"))
    assert device["serial"] == "EXO-CONFORMANCE-1"
    assert device["server_url"].startswith("http://127.0.0.1:")


@pytest.mark.parametrize(
    "method",
    [
        "tampered",
        "foreign_key",
        "forged_key_id",
        "out_of_omega",
        "detector_out_of_bounds",
        "thr_band_out_of_envelope",
        "detector_inconsistent",
        "other_serial",
        "other_model",
        "single_trial_as_set",
    ],
)
def test_every_hostile_document_is_one_our_verification_refuses(method: str) -> None:
    factory = DocumentFactory("EXO-1", "ewalk")
    hostile = getattr(factory, method)(2)
    with pytest.raises(document.DocumentRejected):
        document.verify(
            hostile,
            public_key=factory.key.private_key.public_key(),
            device_serial="EXO-1",
            exo_model="ewalk",
        )
    valid = factory.valid(2)
    assert hostile != valid


@pytest.mark.parametrize("method", ["thr_band_out_of_envelope", "detector_inconsistent"])
def test_the_envelope_documents_are_ones_the_published_schema_cannot_refuse(method: str) -> None:
    """C5's band and hysteresis documents: a device that checks only the schema applies them."""
    from jsonschema import Draft202012Validator

    from exotune.server import contract

    raw = contract.published_bytes(contract.SCHEMA_FILES["threshold-document"])
    validator = Draft202012Validator(json.loads(raw))
    assert list(validator.iter_errors(getattr(DocumentFactory("EXO-1", "ewalk"), method)(5))) == []


def test_the_single_trial_document_is_a_real_one() -> None:
    """C10's document is refused only as a threshold set: it verifies as a single-trial one."""
    factory = DocumentFactory("EXO-1", "ewalk")
    single = document.verify_single_trial(
        factory.single_trial_as_set(8),
        public_key=factory.key.private_key.public_key(),
        device_serial="EXO-1",
        exo_model="ewalk",
    )
    assert single.trial_id == 1


def test_the_other_v10_is_refused_only_by_the_version_order(tmp_path: Path) -> None:
    """C4's re-signed v10 passes checks 1–4; our applier holding v10 refuses it (check 5)."""
    from datetime import datetime

    from exotune.device.applier import OfferStatus, ThresholdApplier
    from exotune.device.state import StateDir

    factory = DocumentFactory("EXO-1", "ewalk")
    applier = ThresholdApplier(
        device_serial="EXO-1",
        exo_model="ewalk",
        public_key=factory.key.private_key.public_key(),
        sample_rate_hz=100.0,
        grf_reference=None,
        save_lkg=StateDir(tmp_path).save_lkg,
    )
    assert applier.offer(factory.valid(10)).status is OfferStatus.PENDING
    assert applier.apply_if_idle() is not None
    other = factory.re_signed(10)
    assert other["thresholds"] != factory.valid(10)["thresholds"]
    issued = [datetime.fromisoformat(d["issued_at"]) for d in (factory.valid(10), other)]
    assert issued[1] > issued[0]
    refused = applier.offer(other)
    assert refused.status is OfferStatus.REJECTED, refused


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--listen", "8765"], "--listen must be HOST:PORT"),
        (["--device-cmd", "firmware --url {server}"], "--device-cmd"),
        (["--public-url", "192.168.1.20:8765"], "--public-url must be an http(s) URL"),
        (["--exo", "rollerblade"], "--exo must be one of"),
    ],
)
def test_a_bad_option_exits_2_before_anything_is_served(
    tmp_path: Path, options: list[str], message: str
) -> None:
    result = CliRunner().invoke(app, ["device", "conformance", "--out", str(tmp_path), *options])
    assert result.exit_code == 2
    assert message in result.stderr
    assert list(tmp_path.iterdir()) == []  # nothing provisioned


def test_a_failed_provisioning_stops_the_server_and_exits(tmp_path: Path) -> None:
    """``--out`` a file: the kit says why and exits (its server thread used to keep it alive)."""
    out = tmp_path / "a-file"
    out.write_text("", encoding="utf-8")
    run = subprocess.run(
        [EXOTUNE, "device", "conformance", "--out", str(out), "--start-timeout-s", "1"],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert run.returncode == 2, run.stderr
    assert "File exists" in run.stderr


def test_sigterm_stops_the_device_and_everything_it_started(tmp_path: Path) -> None:
    """A SIGTERM (a CI timeout) stops the device's whole process group, as Ctrl-C does."""
    import os
    import signal

    marker = f"conformance-sigterm-{os.getpid()}-{time.monotonic_ns()}"
    script = tmp_path / "device.sh"
    sleeper = f"{sys.executable} -c 'import time; time.sleep(300)' {marker}"
    script.write_text(f"{sleeper} &\nexec {sleeper}\n", encoding="utf-8")
    out = tmp_path / "kit"
    kit = subprocess.Popen(
        [EXOTUNE, "device", "conformance", "--out", str(out), "--device-cmd", f"sh {script}"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 60
        while not (out / "device.log").exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        assert len(_pids_named(marker)) == 2, "the device did not start"
        kit.send_signal(signal.SIGTERM)
        assert kit.wait(timeout=60) != 0
        assert _pids_named(marker) == []
    finally:
        if kit.poll() is None:
            kit.kill()


def _pids_named(marker: str) -> list[int]:
    from pathlib import Path as P

    found = []
    for proc in P("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if marker.encode() in (proc / "cmdline").read_bytes():
                    found.append(int(proc.name))
            except OSError:
                continue
    return found


def test_the_kit_answers_a_body_over_the_servers_limit_413() -> None:
    """A device cannot make the kit hold gigabytes: the server's body limit, as JSON."""
    import threading

    from starlette.testclient import TestClient

    from exotune.conformance.app import MAX_BODY_BYTES, create_app
    from exotune.conformance.wire import Wire

    wire = Wire("t0ken", "EXO-1", {})
    with TestClient(create_app(wire, closing=threading.Event())) as client:
        auth = {"Authorization": "Bearer t0ken"}
        big = b"0" * (MAX_BODY_BYTES + 1)
        for method, path, kind in (
            ("POST", "/api/v1/device/state/reported", "application/json"),
            ("PUT", "/api/v1/device/trials/1/chunks/0", "application/octet-stream"),
        ):
            declared = client.request(
                method, path, content=big, headers=auth | {"Content-Type": kind}
            )
            streamed = client.request(
                method, path, content=iter([big]), headers=auth | {"Content-Type": kind}
            )
            for answer in (declared, streamed):
                assert answer.status_code == 413, answer.text
                assert "too large" in answer.json()["detail"]
    assert wire.uploads == []
