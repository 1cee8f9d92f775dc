"""Importing recorded files with a mapping, through the API and the CLI, on SQLite + PostgreSQL.

The ExoMove files here are SYNTHETIC (exotune.core.sim in the preset's assumed layout,
tests/recordings_synth.py): the real record's layout is unknown (docs/import.md).
"""

from __future__ import annotations

import io
import json
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from exotune.cli import app
from exotune.core.recordings import label_count
from exotune.core.trial import Trial
from exotune.interchange import parquet
from exotune.server.db.models import (
    AuditEventRow,
    LabelRow,
    SampleChunkRow,
    TrialRow,
    VisitSessionRow,
)
from exotune.server.settings import Settings
from recordings_synth import exomove_csv, sim_trials, write_exomove_folder

from .factories import count_rows, make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .trialdata import trial_csv

CODE = "S01"
TABLES = (TrialRow, SampleChunkRow, LabelRow, AuditEventRow, VisitSessionRow)

pytestmark = pytest.mark.anyio


async def _session(
    api: Api, *, code: str = CODE, exo_model: str = "ewalk"
) -> tuple[dict[str, str], str]:
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=code, exo_model=exo_model).id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    return headers, f"{API}/sessions/{visit.json()['id']}/trials/import"


def _exomove_files(n: int = 2, subject: str = CODE) -> list[tuple[str, tuple[str, bytes]]]:
    trials = sim_trials(2)
    return [
        (
            "file",
            (
                f"{subject}_trial_{k + 1}.csv",
                exomove_csv(trials[k], trials[1 - k], n=1200).encode(),
            ),
        )
        for k in range(n)
    ]


def _counts(api: Api) -> dict[str, int]:
    with api.db() as s:
        return count_rows(s, *TABLES)


async def _samples(api: Api, headers: dict[str, str], trial_id: int) -> dict[str, Any]:
    got = await api.client.get(f"{API}/trials/{trial_id}/samples", headers=headers)
    assert got.status_code == 200, got.text
    return dict(got.json())


async def test_an_exomove_folder_is_imported_with_the_preset(api: Api) -> None:
    headers, url = await _session(api)
    before = _counts(api)
    response = await api.client.post(
        url, files=_exomove_files(), data={"preset": "exomove"}, headers=headers
    )
    assert response.status_code == 201, response.text
    body = response.json()
    assert body["dry_run"] is False
    assert [f["name"] for f in body["files"]] == ["S01_trial_1.csv", "S01_trial_2.csv"]
    expected_labels = [label_count(t.mode[:1200]) for t in sim_trials(2)]
    assert [(f["samples"], f["labels"], f["resampled"], f["problems"]) for f in body["files"]] == [
        (1200, n, False, []) for n in expected_labels
    ]
    assert body["files"][0]["sample_rate_hz"] == pytest.approx(100.0)
    trials = body["trials"]
    assert [t["status"] for t in trials] == ["imported", "imported"]
    assert [t["sample_count"] for t in trials] == [1200, 1200]
    meta = trials[0]["file_metadata"]
    assert meta["source"] == "imported with mapping exomove"
    assert (meta["subject"], meta["exo_model"], meta["leg"]) == (CODE, "ewalk", "right")
    samples = await _samples(api, headers, trials[0]["id"])
    expected = sim_trials(2)[0].thigh_angle_deg[:1200].astype(np.float32).astype(float)
    assert np.array_equal(np.array(samples["thigh_angle_deg"], dtype=float), expected)
    after = _counts(api)
    assert after["trials"] - before["trials"] == 2
    assert after["audit_events"] - before["audit_events"] == 2  # one entry per trial
    labels = await api.client.get(f"{API}/trials/{trials[0]['id']}/labels", headers=headers)
    assert [x["mode"] for x in labels.json()] == ["walk", "sit", "walk"]


async def test_the_left_leg_and_a_mapping_extending_the_preset(api: Api) -> None:
    headers, url = await _session(api)
    trials = sim_trials(2)
    text = exomove_csv(trials[0], trials[1], n=600).replace("hip_flexion_left", "HipL", 1)
    fix = 'name = "our-exomove"\n[angle.left]\ncolumn = "HipL"\n'
    response = await api.client.post(
        url,
        files={"file": ("S01_a.csv", text.encode())},
        data={"preset": "exomove", "mapping": fix, "leg": "left"},
        headers=headers,
    )
    assert response.status_code == 201, response.text
    trial = response.json()["trials"][0]
    assert trial["file_metadata"]["leg"] == "left"
    assert trial["file_metadata"]["source"] == "imported with mapping our-exomove"
    samples = await _samples(api, headers, trial["id"])
    expected = trials[1].thigh_angle_deg[:600].astype(np.float32).astype(float)
    assert np.array_equal(np.array(samples["thigh_angle_deg"], dtype=float), expected)


async def test_a_dry_run_reports_every_problem_and_stores_nothing(api: Api) -> None:
    headers, url = await _session(api)
    files = _exomove_files()
    name, (filename, data) = files[1]
    lines = data.decode().split("\n")
    lines[5] = lines[5].replace(lines[5].split(",")[1], "abc", 1)
    lines[9] = ",".join([*lines[9].split(",")[:5], "W-X"])
    files[1] = (name, (filename, "\n".join(lines).encode()))
    before = _counts(api)
    response = await api.client.post(
        url, files=files, data={"preset": "exomove", "dry_run": "true"}, headers=headers
    )
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["dry_run"] is True
    assert body["trials"] == []
    assert body["files"][0]["problems"] == []
    assert body["files"][1]["problems"] == [
        {
            "line": 6,
            "column": "hip_flexion_right",
            "message": "value 'abc' is not a number",
        },
        {
            "line": 10,
            "column": "label",
            "message": "unknown transition marker 'W-X'; known: W-S, S-W, W-SA, SA-W, W-SD, "
            "SD-W (add it to labels.markers, or to labels.blank)",
        },
    ]
    good = await api.client.post(
        url, files=files[:1], data={"preset": "exomove", "dry_run": "true"}, headers=headers
    )
    assert good.status_code == 200, good.text
    assert good.json()["files"][0]["samples"] == 1200
    assert _counts(api) == before


async def test_one_bad_file_stores_nothing_and_the_detail_names_the_problems(api: Api) -> None:
    headers, url = await _session(api)
    files = _exomove_files()
    name, (filename, data) = files[1]
    text = data.decode().replace(",W-S\n", ",S-W\n", 1)  # a marker from the wrong mode
    files[1] = (name, (filename, text.encode()))
    before = _counts(api)
    response = await api.client.post(url, files=files, data={"preset": "exomove"}, headers=headers)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert detail.startswith("Nothing was imported: 1 problem in 1 file: S01_trial_2.csv, line ")
    assert "column label: marker 'S-W' (S-W) starts from sit but the mode is walk" in detail
    assert _counts(api) == before


async def test_a_file_of_another_subject_by_name_stores_nothing(api: Api) -> None:
    headers, url = await _session(api)
    files = _exomove_files(subject="S01") + _exomove_files(n=1, subject="S02")
    before = _counts(api)
    response = await api.client.post(url, files=files, data={"preset": "exomove"}, headers=headers)
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == (
        "Nothing was imported: 1 problem in 1 file: S02_trial_1.csv: the file is of subject "
        "'S02' (from its name) but the import is for subject 'S01'."
    )
    assert _counts(api) == before


@pytest.mark.parametrize(
    ("data", "detail"),
    [
        (
            {"preset": "exomoove"},
            "The mapping is not valid: mapping key 'preset': no preset 'exomoove'; "
            "presets: exomove.",
        ),
        (
            {
                "mapping": '{"time": {"column": "t"}, "angle": {"right": {"column": "a", '
                '"unit": "grad"}}, "grf": {"right": {"column": "g"}}}'
            },
            "The mapping is not valid: mapping key 'angle.right.unit': must be 'deg' or 'rad', "
            "got 'grad'.",
        ),
        (
            {"mapping": "time = ["},
            "The mapping is not valid: the mapping is not valid TOML: ",
        ),
        (
            {"preset": "exomove", "mapping": "name_pattern = '(a+)+$'"},
            "The mapping is not valid: mapping key 'name_pattern': is not accepted over the API "
            "(a regular expression from a client could run for minutes);",
        ),
        (
            {"preset": "exomove", "mapping": 'extends = "other"'},
            "The mapping is not valid: mapping key 'extends': is 'other' but the preset "
            "'exomove' was chosen too.",
        ),
    ],
)
async def test_a_bad_mapping_is_a_422_naming_the_key(
    api: Api, data: dict[str, str], detail: str
) -> None:
    headers, url = await _session(api)
    response = await api.client.post(url, files=_exomove_files(1), data=data, headers=headers)
    assert response.status_code == 422, response.text
    assert response.json()["detail"].startswith(detail)


async def test_plain_exotune_files_several_at_once_and_the_file_count_bound(api: Api) -> None:
    headers, url = await _session(api, code="SIM-001")
    files = [("file", (f"t{k}.csv", trial_csv("SIM-001", n=300).encode())) for k in range(3)]
    response = await api.client.post(url, files=files, headers=headers)
    assert response.status_code == 201, response.text
    assert [t["number"] for t in response.json()["trials"]] == [1, 2, 3]
    many = [("file", (f"t{k}.csv", b"x")) for k in range(201)]
    refused = await api.client.post(url, files=many, headers=headers)
    assert refused.status_code == 422, refused.text
    assert refused.json()["detail"] == "201 files in one import; at most 200."


async def test_an_exotune_parquet_file_is_imported(api: Api) -> None:
    headers, url = await _session(api, code="SIM-001")
    trial: Trial = sim_trials(1)[0]
    data = parquet.trial_to_parquet(trial)
    response = await api.client.post(
        url, files={"file": ("t.parquet", data)}, data={"dry_run": "false"}, headers=headers
    )
    assert response.status_code == 201, response.text
    assert response.json()["trials"][0]["sample_count"] == len(trial)
    bad = await api.client.post(url, files={"file": ("b.parquet", b"PAR1 no")}, headers=headers)
    assert bad.status_code == 422, bad.text
    assert bad.json()["detail"].startswith("Nothing was imported: 1 problem in 1 file: b.parquet")


async def test_a_very_long_file_name_is_refused_before_its_name_is_matched(api: Api) -> None:
    # The old ExoMove name_pattern backtracked cubically on such a name (192 kB: 69 s). The
    # multipart parser caps a part's headers at ~4 kB today; the refusal does not rely on it.
    headers, url = await _session(api)
    name = "ewalk/" * 600 + "x"
    files = [("file", (name, b"time,hip_flexion_right\n"))]
    before = _counts(api)
    response = await api.client.post(url, files=files, data={"preset": "exomove"}, headers=headers)
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == (
        f"Nothing was imported: 1 problem in 1 file: {name[:60]}…: the file name has "
        "3601 characters; at most 255."
    )
    assert _counts(api) == before


async def test_more_samples_than_the_import_budget_stops_parsing(api: Api) -> None:
    headers, url = await _session(api, code="SIM-001")
    n = 2_000_000  # the most a Parquet trial file may hold
    big = Trial(
        time_s=np.arange(n) / 1024.0,
        thigh_angle_deg=np.zeros(n),
        grf=np.zeros(n),
        metadata={"subject": "SIM-001"},
    )
    table = pq.read_table(pa.BufferReader(parquet.trial_to_parquet(big)))
    packed = io.BytesIO()  # ~2 MB: three fit in one request body (8 MiB)
    pq.write_table(table, packed, compression="zstd", use_byte_stream_split=["time_s"])
    data = packed.getvalue()
    files = [("file", (f"t{k}.parquet", data)) for k in range(3)]
    response = await api.client.post(url, files=files, data={"dry_run": "true"}, headers=headers)
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == (
        "The files hold more than 5000000 samples in all (reached at t2.parquet); import "
        "them in several smaller parts."
    )


async def test_a_file_of_another_exoskeleton_than_the_subjects_stores_nothing(api: Api) -> None:
    headers, url = await _session(api, exo_model="autonomyo")
    before = _counts(api)
    response = await api.client.post(
        url,
        files=_exomove_files(1),
        data={"preset": "exomove", "mapping": 'exo_model = "ewalk"'},
        headers=headers,
    )
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == (
        "Nothing was imported: 1 problem in 1 file: S01_trial_1.csv: the file is of "
        "exoskeleton 'ewalk' (from the mapping's exo_model) but the subject's exoskeleton "
        "is 'autonomyo'."
    )
    assert _counts(api) == before
    # Without a model in the path or mapping, the subject's model applies.
    response = await api.client.post(
        url, files=_exomove_files(1), data={"preset": "exomove"}, headers=headers
    )
    assert response.status_code == 201, response.text
    meta = response.json()["trials"][0]["file_metadata"]
    assert (meta["exo_model"], meta["source"]) == ("autonomyo", "imported with mapping exomove")


async def test_an_exotune_file_of_another_exoskeleton_stores_nothing(api: Api) -> None:
    headers, url = await _session(api, code="SIM-001", exo_model="autonomyo")
    files = [("file", ("t.csv", trial_csv("SIM-001", n=300).encode()))]  # exo_model: ewalk
    response = await api.client.post(url, files=files, headers=headers)
    assert response.status_code == 422, response.text
    assert response.json()["detail"] == (
        "Nothing was imported: 1 problem in 1 file: t.csv: the file is of exoskeleton "
        "'ewalk', not the subject's 'autonomyo'."
    )


def _cli(settings: Settings, *args: str | Path) -> tuple[int, str, str]:
    env = {"EXOTUNE_DATA_DIR": str(settings.data_dir)}
    if settings.database_url:
        env["EXOTUNE_DATABASE_URL"] = settings.database_url
    result = CliRunner().invoke(app, [str(a) for a in args], env=env)
    return result.exit_code, result.stdout, result.stderr


async def test_the_cli_imports_a_folder_on_this_database(
    api: Api, settings: Settings, tmp_path: Path
) -> None:
    with api.db() as s:
        user = make_user(s, role="clinician", email="importer@clinic.example")
        make_subject(s, code=CODE)
        user_email = user.email
    write_exomove_folder(tmp_path / "rec", subject=CODE, n_files=2)
    before = _counts(api)
    code, out, err = _cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        CODE,
        "--preset",
        "exomove",
        "--dry-run",
        "--json",
    )
    assert code == 0, err
    assert json.loads(out)["trials"] == []
    assert _counts(api) == before
    code, out, err = _cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        CODE,
        "--preset",
        "exomove",
        "--as",
        user_email,
        "--json",
    )
    assert code == 0, err
    result = json.loads(out)
    assert [t["name"] for t in result["trials"]] == [
        "eWalk/S01/trial_1.csv",
        "eWalk/S01/trial_2.csv",
    ]
    after = _counts(api)
    assert after["trials"] - before["trials"] == 2
    assert after["sessions"] - before["sessions"] == 1
    headers = {}
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="observer")))
    samples = await _samples(api, headers, result["trials"][0]["id"])
    assert samples["n_samples"] == 1500
