"""The server as people run it: ``exotune serve`` in its own process, talked to over TCP.

The full path of the issue — subject → device → session → stream and import trials →
label → BO job (in the server's process pool) → proposed set → approval → audit — on
SQLite and PostgreSQL, then ``exotune audit verify`` on what the server wrote; and
``exotune serve --demo`` seeding once, with accounts that log in.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx

from exotune.core.trialio import format_trial
from exotune.server.settings import Settings

from .helpers import acknowledging
from .test_tuning_flow import CODE, outlier_trials
from .trialdata import binary_chunk, bounds, for_subject, gt_labels, json_chunk

EXOTUNE = str(Path(sys.executable).with_name("exotune"))
PASSWORD = "correct horse battery"
API = "/api/v1"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _env(settings: Settings, port: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}
    env |= {"EXOTUNE_DATA_DIR": str(settings.data_dir), "EXOTUNE_PORT": str(port)}
    # the test's own setting (tests/conftest.py: one person proposes and signs in most tests)
    env["EXOTUNE_ALLOW_SELF_APPROVAL"] = str(settings.allow_self_approval).lower()
    if settings.database_url:
        env["EXOTUNE_DATABASE_URL"] = settings.database_url
    return env


def _cli(env: dict[str, str], *args: str, stdin: str = "") -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [EXOTUNE, *args], env=env, input=stdin, capture_output=True, text=True, timeout=120
    )


#: How long ``exotune serve`` may take to answer /readyz: ``--demo`` seeds first (three BO step
#: jobs of its finished run), which took over 60 s beside another pytest worker on 2 cores.
READY_TIMEOUT_S = 240.0


@contextmanager
def running_server(env: dict[str, str], *args: str) -> Iterator[tuple[httpx.Client, list[str]]]:
    """``exotune serve ARGS`` until it answers /readyz; yields a client and its output so far."""
    log = Path(env["EXOTUNE_DATA_DIR"]).parent / f"serve-{env['EXOTUNE_PORT']}.log"
    with log.open("w") as out:
        process = subprocess.Popen(
            [EXOTUNE, "serve", *args], env=env, stdout=out, stderr=subprocess.STDOUT, text=True
        )
    base = f"http://127.0.0.1:{env['EXOTUNE_PORT']}"
    try:
        with httpx.Client(base_url=base, timeout=30) as client:
            deadline = time.monotonic() + READY_TIMEOUT_S
            while time.monotonic() < deadline:
                if process.poll() is not None:
                    raise AssertionError(f"exotune serve exited:\n{log.read_text()}")
                try:
                    if client.get("/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.1)
            else:
                raise AssertionError(f"exotune serve never became ready:\n{log.read_text()}")
            yield client, log.read_text().splitlines()
    finally:
        process.send_signal(signal.SIGTERM)  # uvicorn's graceful shutdown
        try:
            code = process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            process.kill()
            raise AssertionError(
                f"exotune serve did not stop on SIGTERM:\n{log.read_text()}"
            ) from None
    # uvicorn re-raises the SIGTERM it handled once it has shut down cleanly
    assert code in (0, -signal.SIGTERM), log.read_text()
    assert "Application shutdown complete." in log.read_text()


def _token(client: httpx.Client, email: str, password: str = PASSWORD) -> dict[str, str]:
    response = client.post("/api/v1/auth/token", data={"username": email, "password": password})
    assert response.status_code == 200, response.text
    return {"Authorization": f"Bearer {response.json()['access_token']}"}


def _ok(response: httpx.Response, status: int = 201) -> Any:
    assert response.status_code == status, (response.request.url, response.text)
    return response.json()


def create_admin(env: dict[str, str]) -> None:
    """``exotune users create`` of admin@clinic.test (the full path's admin) on ``env``."""
    args = ("users", "create", "--email", "admin@clinic.test", "--role", "admin")
    made = _cli(env, *args, stdin=PASSWORD + "\n")
    assert made.returncode == 0, made.stderr


def test_full_path_through_a_real_server_process(settings: Settings) -> None:
    env = _env(settings, _free_port())
    if settings.database_url:  # production: the schema is upgraded before serving
        upgraded = _cli(env, "db", "upgrade")
        assert upgraded.returncode == 0, upgraded.stderr
    create_admin(env)
    with running_server(env) as (client, _output):
        walk_the_full_path(client)
    verified = _cli(env, "audit", "verify")
    assert verified.returncode == 0, verified.stderr
    assert "chain intact" in verified.stdout


def walk_the_full_path(client: httpx.Client) -> None:
    """The issue's path through a running server, as its users make it; the admin exists.

    Subject, device, session; one trial streamed by the device (JSON and binary chunks, a
    re-send), two imported as files, all labelled; a BO job that improves accuracy; the
    proposed set approved with the password; the audit trail of every step.
    """
    trials = [for_subject(t, CODE) for t in outlier_trials()]
    admin = _token(client, "admin@clinic.test")
    for email, role in (("clin@clinic.test", "clinician"), ("obs@clinic.test", "observer")):
        body = {"email": email, "role": role, "password": PASSWORD}
        _ok(client.post(f"{API}/users", json=body, headers=admin))
    clinician, observer = _token(client, "clin@clinic.test"), _token(client, "obs@clinic.test")

    subject = _ok(
        client.post(f"{API}/subjects", json={"code": CODE, "exo_model": "ewalk"}, headers=clinician)
    )
    device = _ok(
        client.post(f"{API}/devices", json={"serial": "EW-7", "exo_model": "ewalk"}, headers=admin)
    )
    device_auth = {"Authorization": f"Bearer {device['token']}"}
    visit = _ok(
        client.post(
            f"{API}/sessions",
            json={"subject_id": subject["id"], "device_id": device["id"]},
            headers=clinician,
        )
    )

    # Trial 1: streamed by the device (JSON and binary chunks), labelled by the observer.
    streamed = _ok(client.post(f"{API}/sessions/{visit['id']}/trials", headers=observer))
    first = trials[0]
    for seq, (start, stop) in enumerate(bounds(len(first), 8)):
        url = f"{API}/device/trials/{streamed['id']}/chunks/{seq}"
        if seq % 2:
            body = binary_chunk(
                float(first.time_s[start]),
                first.sample_rate_hz,
                first.thigh_angle_deg[start:stop],
                first.grf[start:stop],
            )
            headers = device_auth | {"Content-Type": "application/octet-stream"}
            _ok(client.put(url, content=body, headers=headers))
        else:
            _ok(client.put(url, json=json_chunk(first, start, stop), headers=device_auth))
    resent = client.put(
        f"{API}/device/trials/{streamed['id']}/chunks/0",
        json=json_chunk(first, *bounds(len(first), 8)[0]),
        headers=device_auth,
    )
    assert resent.status_code == 200  # an identical re-send is acknowledged, not stored
    _ok(client.post(f"{API}/trials/{streamed['id']}/stop", headers=observer), 200)
    for label in gt_labels(first):
        _ok(client.post(f"{API}/trials/{streamed['id']}/labels", json=label, headers=observer))
    meta = _ok(client.get(f"{API}/trials/{streamed['id']}", headers=observer), 200)
    assert (meta["sample_count"], meta["chunk_count"], meta["missing_seqs"]) == (
        len(first),
        8,
        [],
    )

    # Trials 2 and 3: recorded elsewhere, imported as files with their labels.
    for k, trial in enumerate(trials[1:], start=2):
        files = {"file": (f"trial{k}.csv", format_trial(trial).encode())}
        _ok(
            client.post(
                f"{API}/sessions/{visit['id']}/trials/import", files=files, headers=clinician
            )
        )

    job = _ok(
        client.post(
            f"{API}/subjects/{subject['id']}/tuning-jobs",
            json={"method": "bo", "pair": "W-SD", "iterations": 8, "seed": 2},
            headers=clinician,
        ),
        202,
    )
    for _ in range(1200):
        job = _ok(client.get(f"{API}/tuning-jobs/{job['id']}", headers=clinician), 200)
        if job["status"] in ("succeeded", "failed", "cancelled"):
            break
        time.sleep(0.1)
    assert job["status"] == "succeeded", job
    assert (
        job["result"]["after"]["overall"]["accuracy"]
        > (job["result"]["before"]["overall"]["accuracy"])
    )

    listed = client.get(f"{API}/subjects/{subject['id']}/threshold-sets", headers=clinician)
    proposed = listed.json()[0]
    assert (proposed["status"], proposed["tuning_job_id"]) == ("proposed", job["id"])
    approved = _ok(
        client.post(
            f"{API}/threshold-sets/{proposed['id']}/approve",
            json={"password": PASSWORD, "meaning": "approved for use"} | acknowledging(proposed),
            headers=clinician | {"If-Match": listed.headers["ETag"]},
        ),
        200,
    )
    assert approved["status"] == "approved"

    audit = _ok(client.get(f"{API}/audit", params={"limit": 500}, headers=admin), 200)
    actions = [event["action"] for event in audit]
    for action in (
        "subject.created",
        "device.created",
        "session.created",
        "trial.started",
        "trial.stopped",
        "label.created",
        "trial.imported",
        "tuning_job.created",
        "tuning_job.succeeded",
        "threshold_set.proposed",
        "threshold_set.approved",
    ):
        assert action in actions, (action, sorted(set(actions)))


def test_serve_demo_seeds_once_and_its_accounts_log_in(tmp_path: Path) -> None:
    env = _env(Settings(data_dir=tmp_path / "data"), _free_port())
    with running_server(env, "--demo") as (client, output):
        text = "\n".join(output)
        assert "seeded 4 simulated subjects" in text
        home = client.get("/")  # the dashboard, its assets from this server only
        assert home.status_code == 200
        assert '<script type="module" src="/static/js/main.js?v=' in home.text
        assert "script-src 'self'" in home.headers["content-security-policy"]
        docs = client.get("/docs").text  # served from the package: a clinic may be offline
        assert "cdn" not in docs.lower()
        script = re.search(r'src="([^"]*swagger-ui-bundle\.js)"', docs)
        assert script is not None, docs
        assert client.get(script.group(1)).status_code == 200
        accounts = dict(re.findall(r"│ (admin|clinician|observer) +│ \S+ +│ (\S+) +│", text))
        assert set(accounts) == {"admin", "clinician", "observer"}
        clinician = _token(client, "clinician@demo.exotune.invalid", accounts["clinician"])
        subjects = _ok(client.get(f"{API}/subjects", headers=clinician), 200)
        assert [s["code"] for s in subjects] == ["SIM-001", "SIM-002", "SIM-003", "SIM-004"]
        assert all("Simulated" in s["notes"] for s in subjects)
        job = _ok(client.get(f"{API}/tuning-jobs/1", headers=clinician), 200)
        assert job["method"] == "bo"
        assert job["status"] in ("queued", "running", "succeeded")
        _ok(client.post(f"{API}/tuning-jobs/1/cancel", headers=clinician), 200)  # keep it short
        # A finished personalization run on SIM-004's open session: three steps over its first
        # two, three and four trials, its budget spent; its candidate proven on the fifth.
        sim4 = subjects[3]
        (visit,) = _ok(
            client.get(f"{API}/sessions", params={"subject_id": sim4["id"]}, headers=clinician),
            200,
        )
        (run,) = _ok(
            client.get(f"{API}/sessions/{visit['id']}/personalization-runs", headers=clinician),
            200,
        )
        assert (run["status"], run["end_reason"], run["pairs"]) == (
            "ended",
            "budget",
            ["W-SA/SA-W"],
        )
        assert run["evaluations"] == {"W-SA/SA-W": 18}
        shown = _ok(client.get(f"{API}/sessions/{visit['id']}", headers=clinician), 200)
        trials = sorted(t["id"] for t in shown["trials"])
        assert [s["trial_ids"] for s in run["steps"]] == [trials[:2], trials[:3], trials[:4]]
        assert [s["job_status"] for s in run["steps"]] == ["succeeded"] * 3
        assert run["candidate"]["step"] == 3
        board = _ok(
            client.get(f"{API}/personalization-runs/{run['id']}/scoreboard", headers=clinician),
            200,
        )
        assert board["unseen"]["trial_ids"] == trials[4:]
        assert board["verdict"]["basis"] == "live trials"
        assert board["ready_to_sign"] is True, board["verdict"]
    accounts_file = tmp_path / "data" / "demo-accounts.txt"
    assert accounts_file.stat().st_mode & 0o077 == 0  # readable by the owner only

    env["EXOTUNE_PORT"] = str(_free_port())
    with running_server(env, "--demo") as (client, output):
        text = "\n".join(output)
        assert "seeded earlier" in text  # a second --demo seeds nothing new
        admin = _token(client, "admin@demo.exotune.invalid", accounts["admin"])
        assert len(_ok(client.get(f"{API}/subjects", headers=admin), 200)) == 4


def test_serve_on_a_port_in_use_says_how_to_choose_another(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = int(taken.getsockname()[1])
        env = _env(Settings(data_dir=tmp_path / "data"), port)
        result = _cli(env, "serve", "--demo")
    assert result.returncode == 2, result.stdout + result.stderr
    message = " ".join(result.stderr.split())
    assert f"port {port} on 127.0.0.1 is in use" in message
    assert f"--port (exotune serve --port {port + 1}) or EXOTUNE_PORT" in message
    assert "Errno" not in result.stderr
    assert not (tmp_path / "data").exists() or not any(
        (tmp_path / "data").iterdir()
    )  # nothing seeded
