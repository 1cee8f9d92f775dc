"""A Python client generated from the served OpenAPI document drives the device path.

``openapi-python-client`` (in a venv of its own: Makefile, clients/requirements.txt) generates
a client from ``/openapi.json`` of a real ``exotune serve`` (SQLite) with the repository's
clients/openapi-python-client.yaml, and says nothing but that it did: a warning would mean an
operation, a body or a response left out (issue 22). The generated package, imported here,
then does what a device does against that server: it reads its twin (200), waits on it
(304 when nothing changes, 200 as soon as an approval does), uploads a JSON and a binary EXO1
chunk (201) and re-sends one (200), and reports the document it applied.
docs/device-channel.md, "The OpenAPI contract and generated clients".
"""

from __future__ import annotations

import importlib
import inspect
import io
import json
import os
import subprocess
import sys
import time
import typing
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import UTC, datetime
from http import HTTPStatus
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import pytest

from exotune.device.chunks import CONTENT_TYPE as BINARY_TYPE
from exotune.device.document import document_hash
from exotune.server.settings import Settings

from .helpers import acknowledging
from .test_live_server import PASSWORD, _env, _free_port, _ok, _token, create_admin, running_server
from .trialdata import binary_chunk, json_chunk, simulated

ROOT = Path(__file__).resolve().parents[2]
GENERATOR_BIN = ROOT / ".venv-clients" / "bin"
CONFIG = ROOT / "clients" / "openapi-python-client.yaml"
PACKAGE = "exotune_client"
API = "/api/v1"
SERIAL = "EW-OAS"
#: The device's operations, as the generator names their modules (FastAPI's operation ids).
OPERATIONS = {
    "get_state": "api.device_twin.get_state_api_v1_device_state_get",
    "report_state": "api.device_twin.report_state_api_v1_device_state_reported_post",
    "signing_key": "api.device_twin.get_signing_key_api_v1_device_signing_key_get",
    "put_chunk": "api.device_ingestion.put_chunk_api_v1_device_trials_trial_id_chunks_seq_put",
}


@dataclass(frozen=True)
class Clinic:
    """The running server: its URL, a client of it and an admin's Authorization header."""

    url: str
    http: httpx.Client
    admin: dict[str, str]


@dataclass(frozen=True)
class Generated:
    """The generator's output and the generated package's modules (by :data:`OPERATIONS`)."""

    output: str
    package: ModuleType
    ops: dict[str, ModuleType]

    def module(self, name: str) -> ModuleType:
        """A module of the generated package by its dotted name under the package."""
        return importlib.import_module(f"{PACKAGE}.{name}")


@pytest.fixture(scope="module")
def clinic(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Clinic]:
    """``exotune serve`` on SQLite with an admin, for every test of this file."""
    env = _env(Settings(data_dir=tmp_path_factory.mktemp("clinic") / "data"), _free_port())
    create_admin(env)
    with running_server(env) as (http, _output):
        yield Clinic(str(http.base_url), http, _token(http, "admin@clinic.test"))


def run_generator(document: Path, out: Path) -> str:
    """``openapi-python-client generate`` of ``document`` into ``out``/exotune_client."""
    generator = GENERATOR_BIN / "openapi-python-client"
    if not generator.exists():
        pytest.fail(f"{generator} is not installed: make .venv-clients/.installed")
    # Its post-generation hooks run `ruff` from PATH: the ruff of its own venv.
    env = os.environ | {"PATH": f"{GENERATOR_BIN}{os.pathsep}{os.environ['PATH']}"}
    args = ["generate", "--path", str(document), "--meta", "none", "--config", str(CONFIG)]
    done = subprocess.run(
        [str(generator), *args, "--output-path", str(out / PACKAGE)],
        env=env,
        cwd=out,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout + done.stderr


@pytest.fixture(scope="module")
def generated(clinic: Clinic, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Generated]:
    """The client generated from the served document, importable for this file's tests."""
    out = tmp_path_factory.mktemp("generated")
    document = out / "openapi.json"
    served = clinic.http.get("/openapi.json")
    assert served.status_code == 200, served.text
    document.write_text(served.text)
    output = run_generator(document, out)
    sys.path.insert(0, str(out))
    importlib.invalidate_caches()
    try:
        package = importlib.import_module(PACKAGE)
        ops = {
            name: importlib.import_module(f"{PACKAGE}.{path}") for name, path in OPERATIONS.items()
        }
        yield Generated(output, package, ops)
    finally:
        sys.path.remove(str(out))
        for name in [m for m in sys.modules if m == PACKAGE or m.startswith(PACKAGE + ".")]:
            del sys.modules[name]


def device_client(generated: Generated, clinic: Clinic, token: str) -> Any:
    """The generated ``AuthenticatedClient`` with a device's token (waits up to 60 s)."""
    client = generated.package.AuthenticatedClient
    return client(base_url=clinic.url, token=token, timeout=httpx.Timeout(60.0))


def provision(clinic: Clinic) -> tuple[int, str, int]:
    """A subject, a device and a session of both: the subject's id, the device's token, the
    session's id (through the API, as the admin)."""
    http, admin = clinic.http, clinic.admin
    subject = _ok(
        http.post(f"{API}/subjects", json={"code": "S-OAS", "exo_model": "ewalk"}, headers=admin)
    )
    device = _ok(
        http.post(f"{API}/devices", json={"serial": SERIAL, "exo_model": "ewalk"}, headers=admin)
    )
    visit = {"subject_id": subject["id"], "device_id": device["id"]}
    session = _ok(http.post(f"{API}/sessions", json=visit, headers=admin))
    return subject["id"], device["token"], session["id"]


def approve_a_set(clinic: Clinic, subject_id: int) -> None:
    """Propose a manual set for the subject and approve it with the admin's signature."""
    http, admin = clinic.http, clinic.admin
    url = f"{API}/subjects/{subject_id}/threshold-sets"
    proposed = _ok(http.post(url, json={"thresholds": {"W-SD": 9.5}}, headers=admin))
    signature = {"password": PASSWORD, "meaning": "approved for use"} | acknowledging(proposed)
    version = {"If-Match": f'"{proposed["version"]}"'}
    approved = _ok(
        http.post(
            f"{API}/threshold-sets/{proposed['id']}/approve",
            json=signature,
            headers=admin | version,
        ),
        200,
    )
    assert approved["status"] == "approved"


def test_the_generator_warns_of_nothing(generated: Generated) -> None:
    """Its one line of output: nothing of the document was left out of the client."""
    assert generated.output.splitlines() == [
        f"Generating {Path(generated.package.__file__).parent}"
    ]


def test_the_client_has_every_device_operation_in_every_form(generated: Generated) -> None:
    models, types = generated.module("models"), generated.module("types")
    state = inspect.signature(generated.ops["get_state"].sync_detailed).parameters
    assert {"wait", "if_none_match"} <= set(state)
    chunk = inspect.signature(generated.ops["put_chunk"].sync_detailed).parameters
    assert {models.ChunkIn, types.File} <= set(typing.get_args(chunk["body"].annotation))
    assert "x_exotune_thresholds_in_force" in chunk  # the binary body's thresholds in force
    report = inspect.signature(generated.ops["report_state"].sync_detailed).parameters
    assert report["body"].annotation is models.ReportIn


def test_the_generated_client_drives_the_device_path(clinic: Clinic, generated: Generated) -> None:
    subject_id, token, session_id = provision(clinic)
    trial = _ok(clinic.http.post(f"{API}/sessions/{session_id}/trials", headers=clinic.admin))
    device = device_client(generated, clinic, token)
    key = generated.ops["signing_key"].sync(client=device)  # what it checks documents with
    assert isinstance(key, generated.module("models").SigningKeyOut)

    document = follow_the_twin(generated, clinic, token, session_id, trial["id"], subject_id)
    in_force = {
        "threshold_set_id": document["threshold_set_id"],
        "document_hash": document_hash(document),
    }
    upload_chunks(generated, device, trial["id"], in_force)
    report = {
        "applied_version": document["version"],
        "applied_document_hash": in_force["document_hash"],
        "applied_at": datetime.now(UTC).isoformat(),
        "recording_trial_id": trial["id"],
        "firmware": "exo-fw 2.1",
    }
    body = generated.module("models").ReportIn.from_dict(report)
    reported = generated.ops["report_state"].sync_detailed(client=device, body=body)
    assert reported.status_code == HTTPStatus.OK, reported.content
    assert reported.parsed.applied_version == document["version"]

    stored = _ok(clinic.http.get(f"{API}/trials/{trial['id']}", headers=clinic.admin), 200)
    assert (stored["chunk_count"], stored["sample_count"], stored["missing_seqs"]) == (2, 200, [])
    devices = _ok(clinic.http.get(f"{API}/devices", headers=clinic.admin), 200)
    (listed,) = [d for d in devices if d["serial"] == SERIAL]
    assert (listed["applied_version"], listed["in_sync"]) == (document["version"], True)


def follow_the_twin(
    generated: Generated,
    clinic: Clinic,
    token: str,
    session_id: int,
    trial_id: int,
    subject_id: int,
) -> dict[str, Any]:
    """Read the twin, wait on it unchanged (304), then while a set is approved (200).

    Returns the signed document of the approved set, as the twin serves it.
    """
    poll = generated.ops["get_state"].sync_detailed
    device = device_client(generated, clinic, token)
    state = poll(client=device)
    assert state.status_code == HTTPStatus.OK, state.content
    assert isinstance(state.parsed, generated.module("models").TwinOut)
    desired = state.parsed.desired
    assert (desired.session_id, desired.active_trial.id) == (session_id, trial_id)
    etag = state.headers["etag"]

    started = time.monotonic()
    held = poll(client=device, wait=0.5, if_none_match=etag)
    assert (held.status_code, held.parsed) == (HTTPStatus.NOT_MODIFIED, None)
    assert time.monotonic() - started >= 0.5

    with ThreadPoolExecutor(1) as pool:
        waiting = pool.submit(poll, client=device, wait=30, if_none_match=etag)
        time.sleep(0.5)  # it waits by now (had it not yet asked, it would see the change: 200 too)
        approve_a_set(clinic, subject_id)
        changed = waiting.result(timeout=60)
    assert changed.status_code == HTTPStatus.OK, changed.content
    assert changed.headers["etag"] != etag
    return dict(changed.parsed.desired.threshold_set.to_dict())


def upload_chunks(
    generated: Generated, device: Any, trial_id: int, in_force: dict[str, Any]
) -> None:
    """Chunk 0 as JSON, chunk 1 as binary EXO1 (201 each), chunk 1 once more (200)."""
    put = generated.ops["put_chunk"].sync_detailed
    recorded = simulated()
    as_json = generated.module("models").ChunkIn.from_dict(
        json_chunk(recorded, 0, 100, thresholds_in_force=in_force)
    )
    stored = put(trial_id, 0, client=device, body=as_json)
    assert stored.status_code == HTTPStatus.CREATED, stored.content
    assert (stored.parsed.seq, stored.parsed.n_samples) == (0, 100)
    exo1 = binary_chunk(
        float(recorded.time_s[100]),
        recorded.sample_rate_hz,
        recorded.thigh_angle_deg[100:200],
        recorded.grf[100:200],
    )
    header = json.dumps(in_force)
    answers = []
    for _ in range(2):
        body = generated.module("types").File(payload=io.BytesIO(exo1), mime_type=BINARY_TYPE)
        answers.append(
            put(trial_id, 1, client=device, body=body, x_exotune_thresholds_in_force=header)
        )
    first, again = answers
    assert first.status_code == HTTPStatus.CREATED, first.content
    assert again.status_code == HTTPStatus.OK, again.content  # stored already: acknowledged
    assert again.parsed.content_hash == first.parsed.content_hash
