"""``exotune device run|simulate``: configuration errors exit 2, an absent server does not."""

from __future__ import annotations

import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from typer.testing import CliRunner

from api.test_live_server import EXOTUNE
from exotune.cli import app
from exotune.core.trial import Trial
from exotune.device.state import StateDir, load_public_key, public_key_pem
from exotune.server.services.signing import load_or_create

from .helpers import API, Clinic, ok, sigterm_once

runner = CliRunner()


def _run(*args: object) -> tuple[int, str, str]:
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


def _closed_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


@pytest.fixture
def token_file(tmp_path: Path) -> Path:
    path = tmp_path / "token"
    path.write_text("not-a-real-token\n")
    return path


@pytest.fixture
def key_file(tmp_path: Path) -> Path:
    """A server public key (PEM), as `exotune server-key --out` writes it."""
    path = tmp_path / "server-key.pem"
    path.write_bytes(public_key_pem(Ed25519PrivateKey.generate().public_key()))
    return path


def _served_key(clinic: Clinic, tmp_path: Path) -> Path:
    """The clinic server's public key, provisioned as a file (the README's recipe)."""
    with clinic.client() as http:
        pem = ok(http.get(f"{API}/device/signing-key"))["pem"]
    path = tmp_path / "server-key.pem"
    path.write_text(pem)
    return path


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"--token-file": "missing"}, "No such file or directory"),
        ({"--token-file": "empty"}, "the token file is empty"),
        ({"--server": "ftp://x"}, "--server must be an http(s) URL"),
        ({"--exo": "exo9000"}, "--exo must be one of ewalk, autonomyo"),
        ({"--server-key": "garbage"}, "not a base64 Ed25519 public key"),
        ({"--mqtt": "http://user:secret@broker"}, "--mqtt must look like mqtt://"),
        ({"--source": "webcam"}, "--source must be none, sim:typical"),
        ({"--server-key": None}, "no server key to verify thresholds with: pass --server-key"),
    ],
    ids=["no-token", "empty-token", "url", "exo", "key", "mqtt", "source", "no-key"],
)
def test_configuration_errors_exit_2(
    tmp_path: Path, token_file: Path, key_file: Path, change: dict[str, str | None], message: str
) -> None:
    (tmp_path / "empty").write_text("\n")
    (tmp_path / "garbage").write_text("hello\n")
    options = {
        "--server": f"http://127.0.0.1:{_closed_port()}",
        "--token-file": str(token_file),
        "--spool": str(tmp_path / "state"),
        "--serial": "EW-9",
        "--exo": "ewalk",
        "--server-key": str(key_file),
    }
    for name, value in change.items():
        if value is None:
            del options[name]
        else:
            options[name] = (
                str(tmp_path / value) if value in ("missing", "empty", "garbage") else value
            )
    code, stdout, stderr = _run("device", "run", *[x for kv in options.items() for x in kv])
    assert code == 2, (stdout, stderr)
    assert stderr.startswith("error: ")
    assert message in stderr.replace("\n", " ")
    assert "secret" not in stderr  # a password in a URL is never echoed
    assert stdout == ""


def test_simulate_starts_without_a_server_and_keeps_going(tmp_path: Path, token_file: Path) -> None:
    code, stdout, stderr = _run(
        "device", "simulate",
        "--server", f"http://127.0.0.1:{_closed_port()}",
        "--token-file", token_file, "--serial", "EW-9", "--state", tmp_path / "state",
        "--drain-timeout-s", "0", "--seed", "2", "--trust-on-first-use",
    )  # fmt: skip
    assert code == 0, stderr
    assert "server unreachable" in stderr
    assert "Table I defaults" in stdout
    assert "mode switches" in stdout


def test_simulate_streams_a_trial_in_server_time(clinic: Clinic, tmp_path: Path) -> None:
    device = clinic.provision("EW-CLI-1", "SIM-CLI-1")
    token = tmp_path / "token"
    token.write_text(device.token)
    started = time.time()
    done = subprocess.run(
        [
            EXOTUNE, "device", "simulate", "--server", clinic.url, "--token-file", str(token),
            "--serial", device.serial, "--state", str(tmp_path / "state"),
            "--server-key", str(_served_key(clinic, tmp_path)),
            "--subject-profile", "outlier", "--seed", "4", "--clock-offset-s", "5",
            "--chunk-s", "0.5",
        ],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert f"trial {device.trial_id} is recording: streaming it" in done.stderr
    with clinic.client() as http:
        trial = ok(http.get(f"{API}/trials/{device.trial_id}"))
        stored = ok(http.get(f"{API}/trials/{device.trial_id}/samples"))
    assert trial["sample_count"] > 3000
    assert trial["missing_seqs"] == []
    assert str(trial["sample_count"]) in done.stdout  # the summary counts what it fed
    assert set(stored["fsm_mode"]) <= {"walk", "sit", "stair_ascent", "stair_descent"}
    # the simulated clock is 5 s fast; the client stamps chunks in server time
    assert started - 1 < stored["time_s"][0] < started + 30
    assert np.all(np.diff(stored["time_s"]) > 0)


def test_a_state_directory_that_pinned_a_key_needs_no_key_option(
    tmp_path: Path, token_file: Path, key_file: Path
) -> None:
    """Provisioned once (the key pinned in the state directory), later starts need no option."""
    StateDir(tmp_path / "state").pin_key(load_public_key(key_file.read_bytes()))
    code, stdout, stderr = _run(
        "device", "simulate",
        "--server", f"http://127.0.0.1:{_closed_port()}",
        "--token-file", token_file, "--serial", "EW-9", "--state", tmp_path / "state",
        "--drain-timeout-s", "0", "--seed", "2",
    )  # fmt: skip
    assert code == 0, stderr
    assert "first use" not in stderr


def test_server_key_writes_the_key_the_server_signs_with(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("EXOTUNE_DATA_DIR", str(tmp_path / "data"))
    code, stdout, stderr = _run("server-key", "--out", tmp_path / "server-key.pem")
    assert code == 0, stderr
    signing = load_or_create(tmp_path / "data" / "signing-key.pem")  # made by the command
    written = load_public_key((tmp_path / "server-key.pem").read_bytes())
    assert public_key_pem(written) == public_key_pem(signing.private_key.public_key())
    assert signing.key_id in stdout
    again = _run("server-key", "--out", tmp_path / "server-key.pem")
    assert again[0] == 2
    assert "exists already" in again[2]
    printed = _run("server-key")
    assert printed[1].strip() == signing.public_info()["pem"].strip()


def test_subject_is_the_person_of_the_simulated_cohort_in_new_trials() -> None:
    from exotune.core.sim import simulate_cohort
    from exotune.device.sources import cohort_subject, simulated_source

    # serve --demo seeds simulate_cohort(4, seed=0, exo "ewalk", profile "mixed").
    demo = simulate_cohort(4, seed=0, exo_model="ewalk", profile="mixed", n_trials=1)
    subject, _ = cohort_subject("sim-004", seed=0, exo_model="ewalk")
    assert subject == demo[3][0]
    assert subject.code == "SIM-004"
    seen: list[Trial] = []
    source = simulated_source(
        profile="mixed", exo_model="ewalk", seed=0, n_trials=1, realtime=False,
        subject_code="SIM-004", on_trial=lambda _i, trial: seen.append(trial),
    )  # fmt: skip
    next(source.samples(threading.Event()))
    (streamed,) = seen
    assert streamed.metadata["subject"] == "SIM-004"
    assert streamed.metadata.get("outlier_kind") == subject.outlier_kind
    # new trials of that person, not the ones its files hold (tuned on those)
    assert len(streamed) != len(demo[3][1][0].trial)
    for bad in ("SIM-000", "SIM-501", "P-004", "SIM-4"):
        with pytest.raises(ValueError, match="a simulated subject code is SIM-001"):
            cohort_subject(bad, seed=0, exo_model="ewalk")


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (["--subject", "Alice"], "--subject: a simulated subject code is SIM-001"),
        (["--subject", "SIM-002", "--subject-profile", "weird"], "typical, outlier or mixed"),
        (["--subject-profile", "mixed"], "--subject-profile must be typical or outlier"),
    ],
)
def test_simulate_refuses_a_bad_subject(
    tmp_path: Path, token_file: Path, options: list[str], message: str
) -> None:
    code, stdout, stderr = _run(
        "device", "simulate", "--server", f"http://127.0.0.1:{_closed_port()}",
        "--token-file", token_file, "--serial", "EW-9", "--state", tmp_path / "state",
        "--drain-timeout-s", "0", "--trust-on-first-use", *options,
    )  # fmt: skip
    assert code == 2, (stdout, stderr)
    assert stderr.startswith("error: ")
    assert message in stderr.replace("\n", " ")


def test_the_transport_option_chooses_stream_or_put(
    tmp_path: Path, token_file: Path, key_file: Path
) -> None:
    from exotune.cli.device import _config

    made = {
        choice: _config(
            server="http://127.0.0.1:8000",
            token_file=token_file,
            serial="EW-9",
            exo="ewalk",
            state_dir=tmp_path / "state",
            server_key=key_file,
            trust_on_first_use=False,
            mqtt=None,
            chunk_s=0.1,
            long_poll_s=30.0,
            transport=choice,
        ).upload_transport
        for choice in ("stream", "put", "http")
    }
    assert made == {"stream": "stream", "put": "put", "http": "http"}
    code, stdout, _stderr = _run("device", "run", "--help")
    assert code == 0
    assert "--transport" in stdout
    assert "[default: stream]" in stdout.replace("\n", " ")


def test_simulate_stops_cleanly_on_sigterm(tmp_path: Path, token_file: Path) -> None:
    """Both device commands stop on SIGTERM as on Ctrl-C (docs/device-channel.md, section 3):
    the partial chunk spooled, the summary printed, exit code 0."""
    code, text = sigterm_once(
        [
            "device",
            "simulate",
            "--server",
            f"http://127.0.0.1:{_closed_port()}",
            "--token-file",
            str(token_file),
            "--serial",
            "EW-9",
            "--state",
            str(tmp_path / "s"),
            "--trust-on-first-use",
            "--realtime",
            "--trials",
            "0",
            "--status-every-s",
            "0.2",
            "--drain-timeout-s",
            "0",
        ],  # fmt: skip
        marker="thresholds",  # a status line: the sample loop runs
    )
    assert code == 0, text
    assert "samples through the FSM" in text  # the summary table
