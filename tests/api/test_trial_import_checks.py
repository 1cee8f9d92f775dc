"""Prosthesis-like logs through the API and the CLI, on SQLite and PostgreSQL: the channel
transforms, the plausibility checks' warnings in every answer, %BW from the subject's mass.

The logs re-shape the REAL OpenSim walking recording (tests/prosthesis_logs.py): 250 Hz,
epoch stamps, a load cell negative in compression, no side.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from exotune.cli import app
from exotune.core.trial import Trial
from exotune.server.db.models import (
    AuditEventRow,
    SampleChunkRow,
    SubjectRow,
    TrialRow,
    VisitSessionRow,
)
from exotune.server.settings import Settings
from prosthesis_logs import (
    LOG_RATE_HZ,
    MAPPING_TOML,
    heel_strikes_s,
    opensim_walk,
    prosthesis_log,
    write_logs,
)

from .factories import count_rows, make_subject, make_token, make_user
from .helpers import API, Api, bearer

TABLES = (SubjectRow, TrialRow, SampleChunkRow, AuditEventRow, VisitSessionRow)

pytestmark = pytest.mark.anyio


async def _session(api: Api, *, weight_kg: float | None = None) -> tuple[dict[str, str], str]:
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="clinician")))
        subject = make_subject(s, code="P01", exo_model="other")
        subject.weight_kg = weight_kg
        subject_id = subject.id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    return headers, f"{API}/sessions/{visit.json()['id']}/trials/import"


def _logs(*variants: str) -> list[tuple[str, tuple[str, bytes]]]:
    return [
        ("file", (f"log_{v}.csv", prosthesis_log(opensim_walk(), variant=v, seed=k).text.encode()))
        for k, v in enumerate(variants)
    ]


def _counts(api: Api) -> dict[str, int]:
    with api.db() as s:
        return count_rows(s, *TABLES)


async def test_warnings_are_in_the_answer_of_a_dry_run_and_of_the_import(api: Api) -> None:
    headers, url = await _session(api)
    files = _logs("plain", "stuck", "nan_short", "drift")
    before = _counts(api)
    dry = await api.client.post(
        url, files=files, data={"mapping": MAPPING_TOML, "dry_run": "true"}, headers=headers
    )
    assert dry.status_code == 200, dry.text
    entries = dry.json()["files"]
    assert [f["problems"] for f in entries] == [[]] * 4
    assert [[w["column"] for w in f["warnings"]] for f in entries] == [
        [],
        ["thigh_angle"],
        ["loadcell_fz"],
        ["timestamp"],
    ]
    assert entries[1]["warnings"][0]["message"].endswith(
        "is the sensor stuck there? (the samples are imported as they are)"
    )
    assert entries[2]["warnings"][0]["message"].startswith("no value (NaN) on ")
    assert entries[3]["warnings"][0]["message"].startswith("the sample rate drifts by ")
    assert _counts(api) == before
    stored = await api.client.post(
        url, files=files, data={"mapping": MAPPING_TOML}, headers=headers
    )
    assert stored.status_code == 201, stored.text
    body = stored.json()
    assert [len(f["warnings"]) for f in body["files"]] == [0, 1, 1, 1]
    meta = body["trials"][0]["file_metadata"]
    assert (meta["leg"], meta["leg_as_recorded"], meta["grf_unit"]) == ("right", "unknown", "N")
    # The stored trial has the source's heel strikes (the load cell flipped by sign = -1).
    samples = await api.client.get(
        f"{API}/trials/{body['trials'][0]['id']}/samples", headers=headers
    )
    got = samples.json()
    trial = Trial(
        time_s=np.array(got["time_s"], dtype=float),
        thigh_angle_deg=np.array(got["thigh_angle_deg"], dtype=float),
        grf=np.array(got["grf"], dtype=float),
    )
    expected = heel_strikes_s(opensim_walk())
    assert len(heel_strikes_s(trial)) == len(expected)
    tolerance = 1 / 60 + 1 / LOG_RATE_HZ
    assert np.max(np.abs(heel_strikes_s(trial) - expected)) <= tolerance
    # The exported trial file still says the side was not known, and the GRF's unit.
    exported = await api.client.get(
        f"{API}/trials/{body['trials'][0]['id']}/export.csv", headers=headers
    )
    assert exported.status_code == 200, exported.text
    head = exported.text.split("\n")[:6]
    assert "# leg: right" in head
    assert "# leg_as_recorded: unknown" in head
    assert "# grf_unit: N" in head


async def test_a_compression_negative_load_cell_read_as_it_is_stores_nothing(api: Api) -> None:
    headers, url = await _session(api)
    before = _counts(api)
    mapping = MAPPING_TOML.replace("sign = -1", "sign = 1")
    response = await api.client.post(
        url, files=_logs("plain"), data={"mapping": mapping}, headers=headers
    )
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert detail.startswith(
        "Nothing was imported: 1 problem in 1 file: log_plain.csv, column loadcell_fz: the "
        "GRF is mostly negative (1st percentile "
    )
    assert "it looks compression-negative; set grf.unknown.sign = -1" in detail
    assert _counts(api) == before


@pytest.mark.parametrize(("weight_kg", "status"), [(72.6, 201), (None, 422)])
async def test_percent_body_weight_takes_the_subjects_body_mass(
    api: Api, weight_kg: float | None, status: int
) -> None:
    headers, url = await _session(api, weight_kg=weight_kg)
    log = prosthesis_log(opensim_walk())
    force = np.interp(log.time_s, opensim_walk().time_s, opensim_walk().grf)
    lines = log.text.rstrip("\n").split("\n")
    rows = [lines[0]]
    for line, value in zip(lines[1:], 100 * force / (72.6 * 9.80665), strict=True):
        fields = line.split(",")
        fields[5] = f"{value:.4f}"
        rows.append(",".join(fields))
    mapping = MAPPING_TOML.replace("sign = -1", "sign = 1").replace('unit = "N"', 'unit = "%BW"')
    data: dict[str, Any] = {"mapping": mapping}
    response = await api.client.post(
        url, files={"file": ("bw.csv", ("\n".join(rows) + "\n").encode())}, data=data,
        headers=headers,
    )  # fmt: skip
    assert response.status_code == status, response.text
    if status == 422:
        assert "grf.unknown.unit is '%BW': converting it to newtons needs the subject's body " \
            "mass, and subject P01 has none" in response.json()["detail"]  # fmt: skip
        return
    samples = await api.client.get(
        f"{API}/trials/{response.json()['trials'][0]['id']}/samples", headers=headers
    )
    peak = float(np.max(samples.json()["grf"]))
    assert peak == pytest.approx(float(np.max(opensim_walk().grf)), rel=0.01)  # newtons again


async def test_the_leg_unknown_of_the_form_and_of_exotune_files(api: Api) -> None:
    headers, url = await _session(api)
    mapping = MAPPING_TOML.replace('leg = "unknown"', "")
    response = await api.client.post(
        url,
        files=_logs("plain"),
        data={"mapping": mapping, "leg": "unknown", "dry_run": "true"},
        headers=headers,
    )
    assert response.status_code == 200, response.text
    refused = await api.client.post(
        url, files={"file": ("t.csv", b"x")}, data={"leg": "unknown"}, headers=headers
    )
    assert refused.status_code == 422, refused.text
    assert refused.json()["detail"].startswith(
        "The leg 'unknown' is for recordings read with a mapping (imported as the right leg)"
    )


def _cli(settings: Settings, *args: str | Path) -> tuple[int, str, str]:
    env = {"EXOTUNE_DATA_DIR": str(settings.data_dir), "COLUMNS": "200"}
    if settings.database_url:
        env["EXOTUNE_DATABASE_URL"] = settings.database_url
    result = CliRunner().invoke(app, [str(a) for a in args], env=env)
    return result.exit_code, result.stdout, result.stderr


async def test_the_cli_reports_the_warnings_and_creates_the_subject_on_this_database(
    api: Api, settings: Settings, tmp_path: Path
) -> None:
    with api.db() as s:
        email = make_user(s, role="clinician", email="importer@clinic.example").email
    write_logs(tmp_path / "logs", opensim_walk(), ("plain", "stuck"))
    (tmp_path / "p.toml").write_text(MAPPING_TOML)
    args = ("import-trials", tmp_path / "logs", "--subject", "P02", "--mapping",
            tmp_path / "p.toml")  # fmt: skip
    code, out, err = _cli(settings, *args, "--dry-run")
    assert code == 0, err
    assert "warning: log_stuck.csv, line 1252, column thigh_angle: the value " in out
    assert "not checked: subject P02 does not exist" in out
    before = _counts(api)
    code, out, err = _cli(settings, *args, "--create-subject", "--exo", "other", "--as", email,
                          "--json")  # fmt: skip
    assert code == 0, err
    answer = json.loads(out)
    assert answer["subject_created"] is True
    assert answer["warnings"] == 1
    assert [len(f["warnings"]) for f in answer["files"]] == [0, 1]
    after = _counts(api)
    assert (after["subjects"] - before["subjects"], after["trials"] - before["trials"]) == (1, 2)
    with api.db() as s:
        created = s.query(AuditEventRow).filter(AuditEventRow.action == "subject.created").all()
        assert [(e.actor, e.after["code"]) for e in created if e.after] == [(email, "P02")]
