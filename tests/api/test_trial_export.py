"""Trial export (CSV, Parquet) and the cohort CSV over HTTP, on SQLite and PostgreSQL.

The acceptance round trip: simulate → import → export CSV and Parquet → import each into
a fresh subject → identical stored samples, labels and evaluations.
"""

from __future__ import annotations

import csv
import io
from dataclasses import replace
from functools import cache
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from exotune.core.pipeline import process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial, parse_trial
from exotune.core.types import TRANSITIONS, UNLABELLED, ThresholdSet, Transition
from exotune.interchange.parquet import read_parquet_trial, trial_to_parquet
from exotune.server.db.models import SubjectRow, TrialRow, VisitSessionRow
from exotune.server.services.samples import load_samples
from exotune.server.services.trial_export import COHORT_COLUMNS
from exotune.server.settings import Settings

from .factories import (
    PASSWORD,
    make_device,
    make_recording_trial,
    make_subject,
    make_token,
    make_user,
)
from .helpers import API, Api, acknowledging, bearer, serving
from .trialdata import binary_chunk, bounds, for_subject, gt_labels

pytestmark = pytest.mark.anyio

PARQUET = "application/vnd.apache.parquet"


@cache
def simulated_trials() -> list[Trial]:
    """Two simulated eWALK trials with every optional column: device velocity and FSM modes.

    The first samples are unlabelled, as when the observer starts late.
    """
    cohort = simulate_cohort(1, seed=5, exo_model="ewalk", profile="outlier", n_trials=2)
    out = []
    for simulated in cohort[0][1]:
        trial = simulated.trial
        assert trial.mode is not None
        thresholds = ThresholdSet.default("ewalk")
        fsm = process_trial(trial, thresholds).timeline(thresholds).mode_per_sample()
        mode = trial.mode.copy()
        mode[:40] = UNLABELLED
        velocity = np.gradient(trial.thigh_angle_deg) * trial.sample_rate_hz
        out.append(replace(trial, mode=mode, fsm_mode=fsm, thigh_velocity_deg_s=velocity))
    return out


@cache
def misaligned_trial() -> Trial:
    """A trial of a misaligned subject: its stair-ascent swings make false sit switches."""
    cohort = simulate_cohort(1, seed=0, exo_model="ewalk", profile="outlier", n_trials=1)
    assert cohort[0][0].outlier_kind == "misaligned"
    return cohort[0][1][0].trial


async def _subject(api: Api, headers: dict[str, str], code: str) -> tuple[int, int]:
    """A new subject and a session of it: (subject id, session id)."""
    subject = await api.client.post(
        f"{API}/subjects", json={"code": code, "exo_model": "ewalk"}, headers=headers
    )
    assert subject.status_code == 201, subject.text
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject.json()["id"]}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    return subject.json()["id"], visit.json()["id"]


async def _import(
    api: Api, headers: dict[str, str], session_id: int, name: str, data: bytes
) -> int:
    response = await api.client.post(
        f"{API}/sessions/{session_id}/trials/import",
        files={"file": (name, data)},
        headers=headers,
    )
    assert response.status_code == 201, response.text
    trials = response.json()["trials"]
    assert len(trials) == 1
    return int(trials[0]["id"])


async def _clinician(api: Api) -> dict[str, str]:
    with api.db() as s:
        return bearer(make_token(s, make_user(s, role="clinician")))


def _stored(api: Api, trial_id: int) -> dict[str, np.ndarray]:
    with api.db() as s:
        return load_samples(s, trial=s.get_one(TrialRow, trial_id))


async def _labels(api: Api, headers: dict[str, str], trial_id: int) -> list[tuple[str, float]]:
    response = await api.client.get(f"{API}/trials/{trial_id}/labels", headers=headers)
    assert response.status_code == 200, response.text
    return [(x["mode"], x["corrected_t_s"]) for x in response.json()]


async def _evaluation(
    api: Api, headers: dict[str, str], trial_id: int, set_id: int | None = None
) -> dict[str, Any]:
    query = "" if set_id is None else f"?threshold_set_id={set_id}"
    response = await api.client.get(f"{API}/trials/{trial_id}/evaluation{query}", headers=headers)
    assert response.status_code == 200, response.text
    return dict(response.json())


def _without_ids(report: dict[str, Any]) -> dict[str, Any]:
    out = {k: v for k, v in report.items() if k != "trial_id"}
    out["trials"] = [{k: v for k, v in t.items() if k != "name"} for t in report["trials"]]
    return out


def _as_subject(csv_text: str, code: str) -> bytes:
    lines = csv_text.splitlines(keepends=True)
    assert lines[0].startswith("# subject: ")
    return (f"# subject: {code}\n" + "".join(lines[1:])).encode()


async def test_round_trip_through_csv_and_parquet(api: Api) -> None:
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="clinician")))
    _, session_id = await _subject(api, headers, "RT-SRC")
    simulated = simulated_trials()[0]
    source = await _import(
        api, headers, session_id, "sim.csv", format_trial(for_subject(simulated, "RT-SRC")).encode()
    )

    as_csv = await api.client.get(f"{API}/trials/{source}/export.csv", headers=headers)
    assert as_csv.status_code == 200, as_csv.text
    assert as_csv.headers["content-type"] == "text/csv; charset=utf-8"
    assert as_csv.headers["content-disposition"] == 'attachment; filename="RT-SRC_1-1.csv"'
    as_parquet = await api.client.get(f"{API}/trials/{source}/export.parquet", headers=headers)
    assert as_parquet.status_code == 200, as_parquet.text
    assert as_parquet.headers["content-type"] == PARQUET
    assert as_parquet.headers["content-disposition"] == 'attachment; filename="RT-SRC_1-1.parquet"'

    exported = parse_trial(as_csv.text, name="export.csv")
    assert dict(exported.metadata) == {
        "subject": "RT-SRC",
        "exo_model": "ewalk",
        "sample_rate_hz": "100.0",
        "leg": "right",
        "source": "simulated",
        "time_origin_s": "0.0",  # an imported trial counts from its first sample
    }
    assert exported.mode is not None
    assert exported.mode[:40].tolist() == [UNLABELLED] * 40
    assert exported.fsm_mode is not None
    np.testing.assert_array_equal(exported.fsm_mode, simulated.fsm_mode)
    metadata = pq.read_table(pa.BufferReader(as_parquet.content)).schema.metadata
    assert metadata[b"exotune.session"] == b"1"
    assert metadata[b"exotune.trial"] == b"1"
    assert metadata[b"exotune.status"] == b"imported"
    from_parquet = read_parquet_trial(as_parquet.content, "export.parquet")
    assert dict(from_parquet.metadata) == dict(exported.metadata)

    _, csv_session = await _subject(api, headers, "RT-CSV")
    via_csv = await _import(
        api, headers, csv_session, "back.csv", _as_subject(as_csv.text, "RT-CSV")
    )
    _, parquet_session = await _subject(api, headers, "RT-PQ")
    rewritten = replace(from_parquet, metadata=dict(from_parquet.metadata) | {"subject": "RT-PQ"})
    via_parquet = await _import(
        api, headers, parquet_session, "back.parquet", trial_to_parquet(rewritten)
    )

    stored = _stored(api, source)
    assert set(stored) == {"time_s", "thigh_angle_deg", "grf", "thigh_velocity_deg_s", "fsm_mode"}
    labels = await _labels(api, headers, source)
    assert len(labels) == 7
    evaluation = _without_ids(await _evaluation(api, headers, source))
    assert evaluation["overall"]["total"] == 6
    for copy in (via_csv, via_parquet):
        again = _stored(api, copy)
        assert set(again) == set(stored)
        for name, values in stored.items():
            assert again[name].dtype == values.dtype
            np.testing.assert_array_equal(again[name], values, err_msg=name)
        assert await _labels(api, headers, copy) == labels
        assert _without_ids(await _evaluation(api, headers, copy)) == evaluation
        # and the copy exports to the same file, but for the subject code
        text = (await api.client.get(f"{API}/trials/{copy}/export.csv", headers=headers)).text
        assert text.splitlines()[1:] == as_csv.text.splitlines()[1:]


async def test_a_trial_streamed_by_a_device_round_trips_too(settings: Settings) -> None:
    """Live trials are the common case: each chunk's t0 is the device's clock at its first
    sample, so the stored times step at chunk boundaries (the clock offset is re-estimated
    between chunks; a sleep-paced loop drifts). Their export must import back as it is."""
    # A minute of 0.1 s chunks sent at once: above the per-device chunk rate limit.
    fast = settings.model_copy(update={"ingest_max_chunks_per_s_per_device": 10_000.0})
    async with serving(fast) as api:
        simulated = simulated_trials()[1]
        with api.db() as s:
            user = make_user(s, role="clinician")
            headers = bearer(make_token(s, user))
            device, token = make_device(s)
            row = make_recording_trial(s, device=device, user=user)
            trial_id = row.id
            code = s.get_one(SubjectRow, s.get_one(VisitSessionRow, row.session_id).subject_id).code
        device_auth = {
            "Authorization": f"Bearer {token}",
            "Content-Type": "application/octet-stream",
        }
        rng = np.random.default_rng(11)
        rate = simulated.sample_rate_hz
        assert simulated.fsm_mode is not None
        # 0.1 s chunks, as exotune device run sends them (10 samples at 100 Hz)
        for seq, (start, stop) in enumerate(bounds(len(simulated), len(simulated) // 10)):
            step_s = float(rng.uniform(-4e-3, 4e-3))  # up to 40 % of a 10 ms interval
            body = binary_chunk(
                float(simulated.time_s[start]) + step_s,
                rate,
                simulated.thigh_angle_deg[start:stop],
                simulated.grf[start:stop],
                fsm_codes=simulated.fsm_mode[start:stop],
            )
            url = f"{API}/device/trials/{trial_id}/chunks/{seq}"
            put = await api.client.put(url, content=body, headers=device_auth)
            assert put.status_code == 201, put.text
        for label in gt_labels(simulated):
            posted = await api.client.post(
                f"{API}/trials/{trial_id}/labels", json=label, headers=headers
            )
            assert posted.status_code == 201, posted.text
        stopped = await api.client.post(f"{API}/trials/{trial_id}/stop", headers=headers)
        assert stopped.status_code == 200, stopped.text

        as_csv = await api.client.get(f"{API}/trials/{trial_id}/export.csv", headers=headers)
        assert as_csv.status_code == 200, as_csv.text
        as_parquet = await api.client.get(
            f"{API}/trials/{trial_id}/export.parquet", headers=headers
        )
        assert as_parquet.status_code == 200, as_parquet.text
        from_parquet = read_parquet_trial(as_parquet.content, "export.parquet")
        assert from_parquet.subject == code

        _, csv_session = await _subject(api, headers, "LIVE-CSV")
        via_csv = await _import(
            api, headers, csv_session, "live.csv", _as_subject(as_csv.text, "LIVE-CSV")
        )
        _, parquet_session = await _subject(api, headers, "LIVE-PQ")
        rewritten = replace(
            from_parquet, metadata=dict(from_parquet.metadata) | {"subject": "LIVE-PQ"}
        )
        via_parquet = await _import(
            api, headers, parquet_session, "live.parquet", trial_to_parquet(rewritten)
        )

        stored = _stored(api, trial_id)
        labels = await _labels(api, headers, trial_id)
        evaluation = _without_ids(await _evaluation(api, headers, trial_id))
        assert evaluation["overall"]["total"] == 6
        for copy in (via_csv, via_parquet):
            again = _stored(api, copy)
            assert set(again) == set(stored)
            for name, values in stored.items():
                np.testing.assert_array_equal(again[name], values, err_msg=name)
            # A live label's corrected time lies between samples; the file carries the mode per
            # sample, so the copy's label sits on the first sample of the new mode.
            copied = await _labels(api, headers, copy)
            assert [mode for mode, _ in copied] == [mode for mode, _ in labels]
            for (_, t_copy), (_, t_live) in zip(copied, labels, strict=True):
                assert 0.0 <= t_copy - t_live < 1.0 / rate + 1e-9
            # The same evaluation; only the label revision differs (7 live posts, 1 import).
            copy_evaluation = _without_ids(await _evaluation(api, headers, copy))
            assert copy_evaluation.pop("label_revision") == 1
            assert copy_evaluation == {k: v for k, v in evaluation.items() if k != "label_revision"}


async def test_export_errors(api: Api) -> None:
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="observer")))
        device, device_token = make_device(s)
        gappy = make_recording_trial(s, device=device, user=make_user(s)).id
    _, session_id = await _subject(api, await _clinician(api), "EX-ERR")
    started = await api.client.post(f"{API}/sessions/{session_id}/trials", headers=headers)
    assert started.status_code == 201, started.text
    empty = started.json()["id"]
    chunk = {"t0": 1.0, "sample_rate_hz": 100.0, "thigh_angle_deg": [1.0, 2.0], "grf": [0.0, 1.0]}
    uploaded = await api.client.put(
        f"{API}/device/trials/{gappy}/chunks/1", json=chunk, headers=bearer(device_token)
    )
    assert uploaded.status_code == 201, uploaded.text
    for suffix in ("csv", "parquet"):
        missing = await api.client.get(f"{API}/trials/999999/export.{suffix}", headers=headers)
        assert missing.status_code == 404
        assert missing.json()["detail"]
        no_samples = await api.client.get(f"{API}/trials/{empty}/export.{suffix}", headers=headers)
        assert no_samples.status_code == 409
        assert no_samples.json()["detail"] == f"Trial {empty} has no samples yet to export."
        gaps = await api.client.get(f"{API}/trials/{gappy}/export.{suffix}", headers=headers)
        assert gaps.status_code == 409
        assert gaps.json()["detail"] == (
            f"Trial {gappy} is missing chunks 0: export needs every chunk."
        )
    anonymous = await api.client.get(f"{API}/cohort.csv")
    assert anonymous.status_code == 401


# --- the cohort ---------------------------------------------------------------------------


def _pooled(reports: list[dict[str, Any]], transition: Transition) -> dict[str, str]:
    """The cohort cells of one set, computed from the evaluation service's per-trial reports."""
    correct = sum(r["transitions"][transition.value]["correct"] for r in reports)
    total = sum(r["transitions"][transition.value]["total"] for r in reports)
    delays = [
        d["delay_s"]
        for r in reports
        for t in r["trials"]
        for d in t["detections"]
        if d["transition"] == transition.value and d["detected"]
    ]
    false = sum(
        1
        for r in reports
        for t in r["trials"]
        for f in t["false_switches"]
        if f"{f['from']}>{f['to']}" == f"{transition.source.value}>{transition.target.value}"
    )
    return {
        "detected": str(correct),
        "missed": str(total - correct),
        "false_switches": str(false),
        "accuracy_pct": repr(100.0 * correct / total) if total else "",
        "mean_delay_s": repr(float(np.mean(delays))) if delays else "",
    }


async def test_cohort_csv_matches_the_evaluation_service(api: Api) -> None:
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        observer = bearer(make_token(s, make_user(s, role="observer")))
        make_subject(s, code="CO-C-EMPTY", exo_model="autonomyo")
    tuned_id, tuned_session = await _subject(api, clinician, "CO-A-TUNED")
    _, plain_session = await _subject(api, clinician, "CO-B-PLAIN")
    tuned_trials = [
        await _import(
            api,
            clinician,
            tuned_session,
            f"t{k}.csv",
            format_trial(for_subject(t, "CO-A-TUNED")).encode(),
        )
        for k, t in enumerate(simulated_trials())
    ]
    plain_trials = [
        await _import(
            api,
            clinician,
            plain_session,
            "p.csv",
            format_trial(for_subject(misaligned_trial(), "CO-B-PLAIN")).encode(),
        )
    ]
    proposed = await api.client.post(
        f"{API}/subjects/{tuned_id}/threshold-sets",
        json={"thresholds": {"W-SD": 24.0, "W-S": 15.0}},
        headers=clinician,
    )
    assert proposed.status_code == 201, proposed.text
    set_id = proposed.json()["id"]
    approved = await api.client.post(
        f"{API}/threshold-sets/{set_id}/approve",
        json={"password": PASSWORD, "meaning": "approved for use"} | acknowledging(proposed.json()),
        headers=clinician | {"If-Match": '"1"'},
    )
    assert approved.status_code == 200, approved.text

    response = await api.client.get(f"{API}/cohort.csv", headers=observer)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "text/csv; charset=utf-8"
    assert response.headers["content-disposition"] == 'attachment; filename="exotune-cohort.csv"'
    reader = csv.DictReader(io.StringIO(response.text))
    assert tuple(reader.fieldnames or ()) == COHORT_COLUMNS
    rows = list(reader)
    assert [(r["subject"], r["transition"]) for r in rows] == [
        (code, t.value) for code in ("CO-A-TUNED", "CO-B-PLAIN", "CO-C-EMPTY") for t in TRANSITIONS
    ]
    by = {(r["subject"], r["transition"]): r for r in rows}
    default = ThresholdSet.default("ewalk")

    tuned_default = [await _evaluation(api, clinician, t) for t in tuned_trials]
    tuned_approved = [await _evaluation(api, clinician, t, set_id) for t in tuned_trials]
    plain_default = [await _evaluation(api, clinician, t) for t in plain_trials]
    approved_doc = tuned_approved[0]["threshold_set"]["thresholds"]
    for transition in TRANSITIONS:
        row = by[("CO-A-TUNED", transition.value)]
        assert row["exo_model"] == "ewalk"
        assert (row["sessions"], row["trials"], row["labelled_trials"]) == ("1", "2", "2")
        total = sum(r["transitions"][transition.value]["total"] for r in tuned_default)
        assert row["gt_transitions"] == str(total)
        assert float(row["default_threshold"]) == default[transition]
        assert row["approved_version"] == "1"
        assert row["approved_at"] == approved.json()["decided_at"].replace("Z", "+00:00")
        assert float(row["approved_threshold"]) == approved_doc[transition.value]
        for name, value in _pooled(tuned_default, transition).items():
            assert row[f"default_{name}"] == value, (transition, name)
        for name, value in _pooled(tuned_approved, transition).items():
            assert row[f"approved_{name}"] == value, (transition, name)
        assert row["threshold_unit"] == ("deg/s" if transition.value in ("W-S", "S-W") else "deg")

        plain = by[("CO-B-PLAIN", transition.value)]
        assert (plain["sessions"], plain["trials"], plain["labelled_trials"]) == ("1", "1", "1")
        for name, value in _pooled(plain_default, transition).items():
            assert plain[f"default_{name}"] == value, (transition, name)
        blank = ("approved_version", "approved_at", "approved_threshold")
        assert all(plain[c] == "" for c in blank)
        assert all(plain[f"approved_{name}"] == "" for name in _pooled(plain_default, transition))

        empty = by[("CO-C-EMPTY", transition.value)]
        assert (empty["sessions"], empty["trials"], empty["labelled_trials"]) == ("0", "0", "0")
        assert float(empty["default_threshold"]) == ThresholdSet.default("autonomyo")[transition]
        assert empty["default_accuracy_pct"] == ""
    assert sum(int(by[("CO-B-PLAIN", t.value)]["default_false_switches"]) for t in TRANSITIONS)
    # Beside the accuracies, the subject's time in a wrong mode (issue 20), as the evaluation says.
    for code, reports, prefix in (
        ("CO-A-TUNED", tuned_default, "default"),
        ("CO-A-TUNED", tuned_approved, "approved"),
        ("CO-B-PLAIN", plain_default, "default"),
    ):
        wrong = sum(r["wrong_mode"]["s"] for r in reports)
        for t in TRANSITIONS:
            assert float(by[(code, t.value)][f"{prefix}_wrong_mode_s"]) == pytest.approx(wrong)
    assert by[("CO-B-PLAIN", "W-S")]["approved_wrong_mode_s"] == ""
    assert by[("CO-C-EMPTY", "W-S")]["default_wrong_mode_s"] == ""
    # the approved set changed what W-SD detects: nobody descends with ICF-2 > 24°
    assert by[("CO-A-TUNED", "W-SD")]["approved_detected"] == "0"
    assert by[("CO-A-TUNED", "W-SD")]["default_detected"] != "0"


async def test_an_imported_files_free_text_source_is_not_exported(api: Api) -> None:
    """Pseudonymous exports: a file's `source` may name a person; only 'simulated' survives."""
    headers = await _clinician(api)
    _, session_id = await _subject(api, headers, "SRC-1")
    trial = for_subject(simulated_trials()[0], "SRC-1")
    named = replace(trial, metadata=dict(trial.metadata) | {"source": "recorded by Jane Roe"})
    trial_id = await _import(api, headers, session_id, "t.csv", format_trial(named).encode())
    for suffix in ("csv", "parquet"):
        response = await api.client.get(f"{API}/trials/{trial_id}/export.{suffix}", headers=headers)
        assert response.status_code == 200, response.text
        assert b"Roe" not in response.content
    exported = parse_trial(
        (await api.client.get(f"{API}/trials/{trial_id}/export.csv", headers=headers)).text
    )
    assert exported.metadata["source"] == "imported file"
