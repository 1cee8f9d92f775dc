"""``exotune device run``: a GRF calibration is demanded only where a force sensor needs one.

With ``--source none`` there is no sensor and no sample, so nothing to calibrate (issue 18:
it refused to start without ``--grf-reference``); a source of samples without its own
calibration still needs ``--grf-reference``, and the error says why.
"""

from __future__ import annotations

import socket
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from typer.testing import CliRunner

from exotune.cli import app
from exotune.core.types import ThresholdSet, Transition
from exotune.device.applier import OfferStatus, ThresholdApplier
from exotune.device.state import StateDir, public_key_pem

from .helpers import SERIAL, make_document, sigterm_once

NEW = ThresholdSet.default("ewalk").with_values({Transition.W_S: 55.0})

#: A sample source whose force sensor has no calibration (a driver that does not know it).
UNCALIBRATED = """
class Uncalibrated:
    sample_rate_hz = 100.0
    grf_reference = None

    def samples(self, stop):
        yield from ()
"""


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def _options(tmp_path: Path) -> list[str]:
    """``device run`` against a server that is not there, with a provisioned key."""
    (tmp_path / "token").write_text("not-a-real-token\n")
    key = tmp_path / "server-key.pem"
    key.write_bytes(public_key_pem(Ed25519PrivateKey.generate().public_key()))
    return [
        "device", "run", "--server", f"http://127.0.0.1:{_closed_port()}",
        "--token-file", str(tmp_path / "token"), "--spool", str(tmp_path / "state"),
        "--serial", "EW-9", "--exo", "ewalk", "--server-key", str(key),
    ]  # fmt: skip


def test_source_none_starts_without_a_grf_reference_and_stops_on_sigterm(tmp_path: Path) -> None:
    # A status line comes from the sample loop: the client runs (and handles SIGTERM).
    code, text = sigterm_once(
        [*_options(tmp_path), "--status-every-s", "0.2"], marker="thresholds Table I;"
    )
    assert code == 0, text
    assert "error" not in text
    assert "running on the Table I defaults of ewalk" in text
    assert "samples through the FSM" in text  # the summary table


def test_a_source_without_calibration_still_needs_grf_reference(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "driver_uncalibrated.py").write_text(UNCALIBRATED)
    monkeypatch.syspath_prepend(str(tmp_path))
    source = "py:driver_uncalibrated:Uncalibrated"
    result = CliRunner().invoke(app, [*_options(tmp_path), "--source", source])
    assert result.exit_code == 2
    assert result.stdout == ""
    message = " ".join(result.stderr.split())
    assert message.startswith(
        f"error: --source {source} has no GRF calibration, and the heel-strike detector needs "
        "one (its thresholds are fractions of the force sensor's loaded level): pass "
        "--grf-reference LEVEL"
    )
    result = CliRunner().invoke(
        app, [*_options(tmp_path), "--source", source, "--grf-reference", "0"]
    )
    assert result.exit_code == 2
    assert "--grf-reference must be above 0" in result.stderr


def test_an_applier_without_calibration_applies_documents_and_refuses_samples(
    tmp_path: Path,
) -> None:
    key = Ed25519PrivateKey.generate()
    applier = ThresholdApplier(
        device_serial=SERIAL,
        exo_model="ewalk",
        public_key=key.public_key(),
        sample_rate_hz=100.0,
        grf_reference=None,
        save_lkg=StateDir(tmp_path).save_lkg,
    )
    assert applier.thresholds == ThresholdSet.default("ewalk")
    assert applier.offer(make_document(key, thresholds=NEW)).status is OfferStatus.PENDING
    record = applier.apply_if_idle()
    assert record is not None
    assert (record.version, record.sample_index) == (1, 0)
    assert applier.thresholds == NEW
    assert applier.history == [record]
    with pytest.raises(ValueError, match="a sample reached a device without a GRF calibration"):
        applier.step(0.0, 5.0, 300.0)
