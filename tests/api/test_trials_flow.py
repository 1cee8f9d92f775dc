"""The full path: subject → device → session → stream or import a trial → label → evaluate."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from exotune.server.db.models import AuditEventRow, LabelRow, SampleChunkRow, TrialRow
from exotune.server.services.chunks import decode_chunk

from .factories import count_rows, make_token, make_user
from .helpers import API, Api, bearer
from .trialdata import binary_chunk, bounds, gt_labels, json_chunk, simulated, trial_csv

pytestmark = pytest.mark.anyio

TRANSITIONS = {"W-S", "S-W", "W-SA", "SA-W", "W-SD", "SD-W"}


async def _setup(api: Api) -> tuple[dict[str, str], dict[str, str], int, int]:
    """Admin headers, device headers, subject id and device id, made over HTTP."""
    with api.db() as s:
        admin = bearer(make_token(s, make_user(s, role="admin")))
    subject = await api.client.post(
        f"{API}/subjects", json={"code": "SIM-001", "exo_model": "ewalk"}, headers=admin
    )
    device = await api.client.post(
        f"{API}/devices", json={"serial": "EW-1", "exo_model": "ewalk"}, headers=admin
    )
    assert subject.status_code == device.status_code == 201
    return admin, bearer(device.json()["token"]), subject.json()["id"], device.json()["id"]


async def test_stream_label_and_evaluate(api: Api) -> None:
    admin, device, subject_id, device_id = await _setup(api)
    with api.db() as s:
        observer = bearer(make_token(s, make_user(s, role="observer")))
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id, "device_id": device_id}, headers=admin
    )
    assert visit.status_code == 201, visit.text
    started = await api.client.post(f"{API}/sessions/{visit.json()['id']}/trials", headers=observer)
    assert started.status_code == 201, started.text
    assert started.json()["status"] == "recording"
    assert started.json()["number"] == 1
    trial_id = started.json()["id"]

    trial = simulated()
    for seq, (start, stop) in enumerate(bounds(len(trial), 10)):
        url = f"{API}/device/trials/{trial_id}/chunks/{seq}"
        if seq % 2 == 0:
            response = await api.client.put(
                url, json=json_chunk(trial, start, stop), headers=device
            )
        else:
            body = binary_chunk(
                float(trial.time_s[start]),
                trial.sample_rate_hz,
                trial.thigh_angle_deg[start:stop],
                trial.grf[start:stop],
            )
            response = await api.client.put(
                url, content=body, headers=device | {"Content-Type": "application/octet-stream"}
            )
        assert response.status_code == 201, response.text
        assert response.json()["n_samples"] == stop - start

    stopped = await api.client.post(f"{API}/trials/{trial_id}/stop", headers=observer)
    assert stopped.status_code == 200
    assert stopped.json()["status"] == "stopped"
    for label in gt_labels(trial):
        made = await api.client.post(
            f"{API}/trials/{trial_id}/labels", json=label, headers=observer
        )
        assert made.status_code == 201, made.text

    meta = (await api.client.get(f"{API}/trials/{trial_id}", headers=observer)).json()
    assert meta["sample_count"] == len(trial)
    assert meta["chunk_count"] == 10
    assert meta["missing_seqs"] == []
    assert meta["received_seqs"] == [{"first": 0, "last": 9}]
    assert meta["label_count"] == 7
    assert meta["sample_rate_hz"] == 100.0

    samples = (await api.client.get(f"{API}/trials/{trial_id}/samples", headers=observer)).json()
    assert samples["n_samples"] == len(trial)
    assert samples["step"] == 1
    for name in ("thigh_angle_deg", "grf"):
        got = np.array(samples[name], dtype=np.float32)
        np.testing.assert_array_equal(got, getattr(trial, name).astype(np.float32))
    np.testing.assert_allclose(samples["time_s"], trial.time_s, atol=1e-9)
    assert "thigh_velocity_deg_s" not in samples or samples["thigh_velocity_deg_s"] is None

    decimated = await api.client.get(
        f"{API}/trials/{trial_id}/samples", params={"max_points": 500}, headers=observer
    )
    assert len(decimated.json()["time_s"]) <= 500

    evaluation = await api.client.get(f"{API}/trials/{trial_id}/evaluation", headers=observer)
    assert evaluation.status_code == 200, evaluation.text
    report = evaluation.json()
    assert set(report["transitions"]) == TRANSITIONS
    assert report["overall"]["total"] == 6
    assert report["overall"]["accuracy"] >= 80
    detections = report["trials"][0]["detections"]
    assert {d["transition"] for d in detections} == TRANSITIONS
    assert report["threshold_set"]["source"] == "table_i"
    assert report["window"] == {"early_s": 1.0, "late_strides": 1.0}
    assert report["labelled_s"] > 0
    assert report["false_switches"]["count"] == len(report["trials"][0]["false_switches"])
    assert report["wrong_mode"]["s"] == pytest.approx(report["trials"][0]["wrong_mode_s"])
    # The window is a setting: a tighter one detects fewer; a bad one is a 422 in words.
    tight = await api.client.get(
        f"{API}/trials/{trial_id}/evaluation",
        params={"early_s": 0, "late_strides": 0.05},
        headers=observer,
    )
    assert tight.status_code == 200, tight.text
    assert tight.json()["window"] == {"early_s": 0.0, "late_strides": 0.05}
    assert tight.json()["overall"]["correct"] < report["overall"]["correct"]
    for bad in ({"early_s": -1}, {"late_strides": 0}, {"late_strides": "wide"}):
        refused = await api.client.get(
            f"{API}/trials/{trial_id}/evaluation", params=bad, headers=observer
        )
        assert refused.status_code == 422, (bad, refused.text)

    with api.db() as s:
        actions = [a for (a,) in s.query(AuditEventRow.action).order_by(AuditEventRow.id)]
    assert actions[:4] == ["subject.created", "device.created", "session.created", "trial.started"]
    assert "trial.stopped" in actions
    assert actions.count("label.created") == 7


async def test_import_a_trial_file(api: Api) -> None:
    admin, _device, subject_id, _ = await _setup(api)
    visit = await api.client.post(f"{API}/sessions", json={"subject_id": subject_id}, headers=admin)
    session_id = visit.json()["id"]
    text = trial_csv("SIM-001")
    imported = await api.client.post(
        f"{API}/sessions/{session_id}/trials/import",
        files={"file": ("sim-001.csv", text.encode(), "text/csv")},
        headers=admin,
    )
    assert imported.status_code == 201, imported.text
    meta = imported.json()["trials"][0]
    trial = simulated()
    assert meta["status"] == "imported"
    assert meta["name"] is None  # file names are not kept: the file is traced by its digest
    (sent,) = imported.json()["files"]
    assert sent["name"] == "sim-001.csv"
    assert sent["sha256"] == hashlib.sha256(text.encode()).hexdigest()
    assert sent["trial_id"] == meta["id"]
    assert meta["sample_count"] == len(trial)
    assert meta["chunk_count"] == 7
    assert meta["label_count"] == 7
    assert meta["missing_seqs"] == []
    assert meta["file_metadata"]["subject"] == "SIM-001"

    labels = (await api.client.get(f"{API}/trials/{meta['id']}/labels", headers=admin)).json()
    assert [x["client_id"] for x in labels] == [f"import-{i}" for i in range(7)]
    assert [x["mode"] for x in labels][:3] == ["walk", "sit", "walk"]
    assert labels[1]["corrected_t_s"] == pytest.approx(8.44)

    with api.db() as s:
        rows = s.query(SampleChunkRow).filter_by(trial_id=meta["id"]).order_by(SampleChunkRow.seq)
        times = np.concatenate([decode_chunk(r)["time_s"] for r in rows])
    np.testing.assert_allclose(times, trial.time_s, atol=1e-6)

    report = (await api.client.get(f"{API}/trials/{meta['id']}/evaluation", headers=admin)).json()
    assert report["overall"]["total"] == 6
    assert report["overall"]["accuracy"] >= 80


async def test_a_bad_trial_file_names_line_and_column_and_writes_nothing(api: Api) -> None:
    admin, _device, subject_id, _ = await _setup(api)
    visit = await api.client.post(f"{API}/sessions", json={"subject_id": subject_id}, headers=admin)
    url = f"{API}/sessions/{visit.json()['id']}/trials/import"
    lines = trial_csv("SIM-001", n=50).splitlines()
    header_at = next(i for i, line in enumerate(lines) if line.startswith("time_s"))
    columns = lines[header_at].split(",")
    row = lines[header_at + 3].split(",")
    row[columns.index("grf")] = "heavy"
    lines[header_at + 3] = ",".join(row)
    with api.db() as s:
        before = count_rows(s, TrialRow, SampleChunkRow, LabelRow, AuditEventRow)
    bad = await api.client.post(
        url, files={"file": ("bad.csv", "\n".join(lines).encode(), "text/csv")}, headers=admin
    )
    assert bad.status_code == 422, bad.text
    detail = bad.json()["detail"]
    assert f"line {header_at + 4}" in detail, detail
    assert "column grf" in detail, detail
    other = await api.client.post(
        url, files={"file": ("x.csv", trial_csv("S-OTHER", n=50).encode())}, headers=admin
    )
    assert other.status_code == 422
    assert "'S-OTHER'" in other.json()["detail"]
    binary = await api.client.post(url, files={"file": ("x.csv", b"\xff\xfe\x00")}, headers=admin)
    assert binary.status_code == 422, binary.text
    with api.db() as s:
        assert count_rows(s, TrialRow, SampleChunkRow, LabelRow, AuditEventRow) == before
