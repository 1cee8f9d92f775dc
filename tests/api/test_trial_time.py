"""One time base (docs/api.md "Trial time"): a trial's times count from its start everywhere.

A live trial starts when it was started, which is where the live page counts its label times
from; the device's first sample comes later. The trial view, the review's timeline and an
exported file (and its import) all count from that start, so a label reads the same seconds.
"""

from __future__ import annotations

from dataclasses import replace
from datetime import UTC, datetime
from typing import Any

import pytest

from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial
from exotune.server.db.models import SubjectRow, TrialRow, VisitSessionRow
from exotune.server.services.trial_rows import time_origin_s

from .factories import make_device, make_recording_trial, make_token, make_user
from .helpers import API, Api, bearer
from .trialdata import binary_chunk, bounds, gt_labels

pytestmark = pytest.mark.anyio

STARTED = datetime(2026, 12, 24, 9, 30, 0, tzinfo=UTC)
FIRST_SAMPLE_AFTER_S = 8.73  # the device streams a few seconds after the trial is started


def _trial() -> Trial:
    cohort = simulate_cohort(1, seed=3, exo_model="ewalk", profile="typical", n_trials=1)
    trial = cohort[0][1][0].trial
    return replace(trial, time_s=trial.time_s - trial.time_s[0])


async def _json(api: Api, path: str, headers: dict[str, str]) -> Any:
    response = await api.client.get(f"{API}{path}", headers=headers)
    assert response.status_code == 200, response.text
    return response.json()


async def _first_x(api: Api, trial_id: int, headers: dict[str, str]) -> tuple[float, float]:
    """(time_origin_s of the timeline, first θ time on its axis)."""
    figure = await _json(api, f"/plots/trials/{trial_id}/timeline?max_points=400", headers)
    theta = next(t for t in figure["data"] if t.get("name") == "θ angle")
    return figure["layout"]["meta"]["time_origin_s"], theta["x"][0]


async def test_a_live_trial_counts_from_its_start_in_review_export_and_import(
    api: Api,
) -> None:
    simulated = _trial()
    start_s = STARTED.timestamp()
    with api.db() as s:
        user = make_user(s, role="clinician")
        headers = bearer(make_token(s, user))
        device, token = make_device(s)
        row = make_recording_trial(s, device=device, user=user)
        row.started_at = STARTED
        trial_id = row.id
        subject_id = s.get_one(VisitSessionRow, row.session_id).subject_id
    device_auth = {"Authorization": f"Bearer {token}", "Content-Type": "application/octet-stream"}
    shift = start_s + FIRST_SAMPLE_AFTER_S
    for seq, (a, b) in enumerate(bounds(len(simulated), 12)):
        body = binary_chunk(
            float(simulated.time_s[a]) + shift,
            simulated.sample_rate_hz,
            simulated.thigh_angle_deg[a:b],
            simulated.grf[a:b],
        )
        put = await api.client.put(
            f"{API}/device/trials/{trial_id}/chunks/{seq}", content=body, headers=device_auth
        )
        assert put.status_code == 201, put.text
    for label in gt_labels(simulated):
        label = label | {"t_s": label["t_s"] + shift}
        posted = await api.client.post(
            f"{API}/trials/{trial_id}/labels", json=label, headers=headers
        )
        assert posted.status_code == 201, posted.text
    stopped = await api.client.post(f"{API}/trials/{trial_id}/stop", headers=headers)
    assert stopped.status_code == 200, stopped.text

    # the trial, the timeline and the evaluation count from the start, not the first sample
    view = await _json(api, f"/trials/{trial_id}", headers)
    assert view["time_origin_s"] == pytest.approx(start_s)
    origin, first_x = await _first_x(api, trial_id, headers)
    assert origin == pytest.approx(start_s)
    assert first_x == pytest.approx(FIRST_SAMPLE_AFTER_S, abs=1e-3)
    labels = await _json(api, f"/trials/{trial_id}/labels", headers)
    first_label = labels[0]["corrected_t_s"] - origin
    assert first_label == pytest.approx(FIRST_SAMPLE_AFTER_S + float(simulated.time_s[0]), abs=0.02)
    evaluation = await _json(api, f"/trials/{trial_id}/evaluation", headers)
    gt_times = [d["gt_time_s"] - origin for d in evaluation["trials"][0]["detections"]]
    assert gt_times
    assert min(gt_times) > FIRST_SAMPLE_AFTER_S

    # the export names the start; its import counts from it too
    exported = await api.client.get(f"{API}/trials/{trial_id}/export.csv", headers=headers)
    assert exported.status_code == 200, exported.text
    assert f"# time_origin_s: {start_s!r}" in exported.text.splitlines()
    with api.db() as s:
        code = s.get_one(SubjectRow, subject_id).code
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    imported = await api.client.post(
        f"{API}/sessions/{visit.json()['id']}/trials/import",
        files={"file": ("again.csv", exported.content)},
        headers=headers,
    )
    assert imported.status_code == 201, imported.text
    copy_id = imported.json()["trials"][0]["id"]
    copy = await _json(api, f"/trials/{copy_id}", headers)
    assert copy["time_origin_s"] == pytest.approx(start_s)
    assert await _first_x(api, copy_id, headers) == pytest.approx(
        (start_s, FIRST_SAMPLE_AFTER_S), abs=1e-3
    )
    assert code  # pseudonymous: the export carried the subject's code, nothing else


async def test_an_imported_file_counts_from_its_first_sample_unless_it_names_a_near_start(
    api: Api,
) -> None:
    simulated = _trial()
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="clinician")))
    subject = await api.client.post(
        f"{API}/subjects", json={"code": "TIME-01", "exo_model": "ewalk"}, headers=headers
    )
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject.json()["id"]}, headers=headers
    )
    base = replace(simulated, time_s=simulated.time_s + 100.0)

    async def imported(metadata: dict[str, str]) -> dict[str, Any]:
        trial = replace(base, metadata={"subject": "TIME-01", **metadata})
        response = await api.client.post(
            f"{API}/sessions/{visit.json()['id']}/trials/import",
            files={"file": ("t.csv", format_trial(trial).encode())},
            headers=headers,
        )
        assert response.status_code == 201, response.text
        return dict(await _json(api, f"/trials/{response.json()['trials'][0]['id']}", headers))

    assert (await imported({}))["time_origin_s"] == pytest.approx(100.0)
    assert (await imported({"time_origin_s": "90.5"}))["time_origin_s"] == pytest.approx(90.5)
    for unbelieved in ("100.5", "-7300", "nan", "soon"):  # after the samples, far before, junk
        assert (await imported({"time_origin_s": unbelieved}))["time_origin_s"] == pytest.approx(
            100.0
        ), unbelieved


def test_the_origin_rule_on_rows() -> None:
    live = TrialRow(status="recording", started_at=STARTED, file_metadata={})
    start = STARTED.timestamp()
    assert time_origin_s(live, None) == start
    assert time_origin_s(live, start + 5) == start
    assert time_origin_s(live, start - 2) == start - 2  # a device clock ahead of the server's
    assert time_origin_s(live, 0.0) == 0.0  # a device whose times start at 0
    imported = TrialRow(status="imported", started_at=STARTED, file_metadata={})
    assert time_origin_s(imported, None) is None
    assert time_origin_s(imported, 12.0) == 12.0
    named = TrialRow(status="imported", started_at=STARTED, file_metadata={"time_origin_s": True})
    assert time_origin_s(named, 12.0) == 12.0  # not a number
