"""Tuning jobs of pair "all": the three pairs one after another, chained, stored, resumed."""

from __future__ import annotations

import asyncio
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from sqlalchemy import bindparam, inspect, select, text
from threadpoolctl import threadpool_limits

from exotune.core.trialio import format_trial
from exotune.core.tuning import Observation, tune_pairs
from exotune.core.types import TRANSITIONS, Mode, Pair, ThresholdSet
from exotune.server.db.base import UtcDateTime, utcnow
from exotune.server.db.engine import make_engine
from exotune.server.db.migrate import current_revision, upgrade
from exotune.server.db.models import BoObservationRow, SubjectRow, ThresholdSetRow, TuningJobRow
from exotune.server.jobs.runner import run_job
from exotune.server.services.evaluation import subject_trials
from exotune.server.settings import Settings

from .factories import make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .test_dashboard_api import _downgrade
from .test_tuning_flow import CODE, _subject_with_trials, _wait, outlier_trials
from .trialdata import for_subject

pytestmark = pytest.mark.anyio
PAIRS = [p.value for p in Pair]
ITERATIONS = 6


def _changed(document: dict[str, Any], base: ThresholdSet) -> set[str]:
    """The transitions whose threshold differs from ``base`` (and nothing else may)."""
    tuned = ThresholdSet.from_dict(document)
    assert tuned.thr_band_deg == base.thr_band_deg
    assert tuned.detector == base.detector
    return {t.value for t in TRANSITIONS if tuned[t] != base[t]}


def _allowed(pairs: list[str]) -> set[str]:
    return {t.value for p in pairs for t in Pair.parse(p).transitions}


async def _proposed(api: Api, subject_id: int, headers: dict[str, str]) -> dict[str, Any]:
    response = await api.client.get(f"{API}/subjects/{subject_id}/threshold-sets", headers=headers)
    assert response.status_code == 200, response.text
    (row,) = [s for s in response.json() if s["status"] == "proposed"]
    return dict(row)


async def test_all_pairs_bo_job_tunes_the_three_in_order(api: Api) -> None:
    clinician, subject_id, _ = await _subject_with_trials(api)
    url = f"{API}/subjects/{subject_id}/tuning-jobs"
    bad = await api.client.post(url, json={"method": "bo", "pair": "every"}, headers=clinician)
    assert bad.status_code == 422
    assert "'all'" in bad.json()["detail"]

    started = await api.client.post(
        url,
        json={"method": "bo", "pair": "ALL", "iterations": ITERATIONS, "seed": 1},
        headers=clinician,
    )
    assert started.status_code == 202, started.text
    assert started.json()["pair"] == "all"
    job = await _wait(api, started.json()["id"], clinician)
    assert job["status"] == "succeeded", job

    total = 3 * ITERATIONS
    assert job["progress"]["iteration"] == job["progress"]["total"] == total
    assert job["progress"]["pair"] == "W-SD/SD-W"
    assert [row["iteration"] for row in job["trace"]] == list(range(1, total + 1))
    assert [row["pair"] for row in job["trace"]] == [p for p in PAIRS for _ in range(ITERATIONS)]
    with api.db() as s:
        stored = s.scalars(
            select(BoObservationRow.pair)
            .where(BoObservationRow.job_id == job["id"])
            .order_by(BoObservationRow.iteration)
        ).all()
    assert list(stored) == [p for p in PAIRS for _ in range(ITERATIONS)]

    result = job["result"]
    assert result["pair"] == "all"
    assert result["ran"] == PAIRS
    assert result["stopped"] is False
    assert [r["pair"] for r in result["results"]] == PAIRS
    assert result["evaluations"] == total
    assert len(result["after"]["trials"]) == 1  # trials 1-2 train every pair; 3 evaluates
    # Pair k starts from pair k-1's thresholds.
    for previous, current in zip(result["results"], result["results"][1:], strict=False):
        go, back = Pair.parse(current["pair"]).transitions
        values = previous["thresholds"]["thresholds"]
        assert current["trace"][0]["thresholds"] == [values[go.value], values[back.value]]

    proposed = await _proposed(api, subject_id, clinician)
    assert proposed["tuning_job_id"] == job["id"]
    assert proposed["thresholds"] == result["thresholds"]
    base = ThresholdSet.default("ewalk")
    changed = _changed(proposed["thresholds"], base)
    assert changed
    assert changed <= _allowed(result["ran"])
    metrics = proposed["metrics"]
    assert metrics["before_overall_accuracy"] == result["before"]["overall"]["accuracy"]
    assert metrics["after_overall_accuracy"] == result["after"]["overall"]["accuracy"]
    assert metrics["after_overall_accuracy"] >= metrics["before_overall_accuracy"]
    assert metrics["evaluations"] == total
    assert metrics["pairs"] == PAIRS
    assert set(metrics["best_j_by_pair"]) == set(PAIRS)
    # The set as a whole is proven on the unseen trials, and offered.
    assert (metrics["offered"], metrics["reason"]) == (True, result["proof"]["reason"])
    assert result["threshold_set"] == {
        "proposed": True,
        "id": proposed["id"],
        "version": proposed["version"],
        "offered": True,
    }


async def test_all_pairs_sba_job(api: Api) -> None:
    clinician, subject_id, _ = await _subject_with_trials(api)
    started = await api.client.post(
        f"{API}/subjects/{subject_id}/tuning-jobs",
        json={"method": "sba", "pair": "all"},
        headers=clinician,
    )
    assert started.status_code == 202, started.text
    job = await _wait(api, started.json()["id"], clinician)
    assert job["status"] == "succeeded", job
    assert job["trace"] == []
    assert [r["pair"] for r in job["result"]["results"]] == PAIRS
    # This small-step-descent subject's eq. 5 W-SD/SD-W lie next to / across its own ICF-2
    # values; SBA's margin step moves both to the centre of the gap between its walking and
    # its descent steps, which lifts W-SD and SD-W on trial 3. The other pairs change nothing
    # there and are not chained into the set.
    result = job["result"]
    assert _changed(result["thresholds"], ThresholdSet.default("ewalk")) == {"W-SD", "SD-W"}
    descent = result["results"][2]
    assert sum("moved to the gap's centre" in n for n in descent["notes"]) == 2
    assert result["proof"]["offered"] is True, result["proof"]["reason"]
    proposed = await _proposed(api, subject_id, clinician)
    assert proposed["thresholds"] == result["thresholds"]
    assert result["threshold_set"] == {
        "proposed": True,
        "id": proposed["id"],
        "version": proposed["version"],
        "offered": True,
    }


async def _subject_without_descent(api: Api, *, keep: Mode | None = None) -> tuple[Any, int]:
    """Clinician headers and a subject of 3 trials whose stair-descent labels say walk.

    With ``keep``, every mode but walk and ``keep`` is relabelled walk too.
    """
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=clinician
    )
    assert visit.status_code == 201, visit.text
    for k, trial in enumerate(outlier_trials()):
        assert trial.mode is not None
        gone = [m.code for m in Mode if m not in (Mode.WALK, keep)] if keep else []
        gone = gone or [Mode.STAIR_DESCENT.code]
        mode = np.where(np.isin(trial.mode, gone), Mode.WALK.code, trial.mode).astype(np.int8)
        text = format_trial(for_subject(replace(trial, mode=mode), CODE))
        response = await api.client.post(
            f"{API}/sessions/{visit.json()['id']}/trials/import",
            files={"file": (f"t{k}.csv", text.encode())},
            headers=clinician,
        )
        assert response.status_code == 201, response.text
    return clinician, subject_id


async def test_all_pairs_job_tunes_the_pairs_with_data_and_notes_the_other(api: Api) -> None:
    clinician, subject_id = await _subject_without_descent(api)
    started = await api.client.post(
        f"{API}/subjects/{subject_id}/tuning-jobs",
        json={"method": "bo", "pair": "all", "iterations": ITERATIONS, "seed": 1},
        headers=clinician,
    )
    assert started.status_code == 202, started.text
    job = await _wait(api, started.json()["id"], clinician)
    assert job["status"] == "succeeded", job
    result = job["result"]
    assert result["pair"] == "all"
    assert result["ran"] == ["W-S/S-W", "W-SA/SA-W"]
    (reason,) = result["skipped"].values()
    assert list(result["skipped"]) == ["W-SD/SD-W"]
    assert "none of the trials contains a W-SD ground-truth transition" in reason
    assert f"W-SD/SD-W not tuned: {reason}" in result["notes"]
    assert {row["pair"] for row in job["trace"]} == {"W-S/S-W", "W-SA/SA-W"}
    # The sit and stair-ascent pairs already work with Table I for this subject: whatever BO
    # finds changes nothing on their unseen trials, so neither is chained into the set, the
    # set changes no threshold, and no set is proposed (the skipped pair is not touched).
    assert result["proof"]["changed"] is False
    assert result["thresholds"] == ThresholdSet.default("ewalk").to_dict()
    assert result["threshold_set"] == {
        "proposed": False,
        "message": "No threshold set proposed: it changes no threshold.",
    }
    for pair_result in result["results"]:
        assert not pair_result["proof"]["offered"], pair_result["proof"]["reason"]


async def test_all_pairs_job_fails_only_when_no_pair_can_be_tuned(api: Api) -> None:
    # Only sitting is labelled: the sit pair is tuned, both stair pairs noted.
    clinician, subject_id = await _subject_without_descent(api, keep=Mode.SIT)
    sit = await api.client.post(
        f"{API}/subjects/{subject_id}/tuning-jobs",
        json={"method": "gsa", "pair": "all"},
        headers=clinician,
    )
    job = await _wait(api, sit.json()["id"], clinician)
    assert job["status"] == "succeeded", job
    assert job["result"]["ran"] == ["W-S/S-W"]
    assert list(job["result"]["skipped"]) == ["W-SA/SA-W", "W-SD/SD-W"]

    # Only walking is labelled: nothing to tune at all, the job fails and says why per pair.
    with api.db() as s:
        nothing = make_subject(s, code="SIM-002").id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": nothing}, headers=clinician
    )
    walk_only = outlier_trials()[0]
    labels = np.full(walk_only.time_s.shape, Mode.WALK.code, dtype=np.int8)
    text = format_trial(for_subject(replace(walk_only, mode=labels), "SIM-002"))
    imported = await api.client.post(
        f"{API}/sessions/{visit.json()['id']}/trials/import",
        files={"file": ("walk.csv", text.encode())},
        headers=clinician,
    )
    assert imported.status_code == 201, imported.text
    failed = await api.client.post(
        f"{API}/subjects/{nothing}/tuning-jobs",
        json={"method": "gsa", "pair": "all"},
        headers=clinician,
    )
    job = await _wait(api, failed.json()["id"], clinician)
    assert job["status"] == "failed"
    assert job["error"].startswith("Tuning cannot run: no pair can be tuned on these trials (")
    for pair in PAIRS:
        assert f"{pair}: " in job["error"]


async def test_an_interrupted_all_pairs_bo_job_resumes_pair_by_pair(api: Api) -> None:
    """Stored: pair 1 complete, pair 2 after 2 evaluations; the rerun ends as one run would."""
    clinician, subject_id, _ = await _subject_with_trials(api)
    with api.db() as s:
        subject = s.get_one(SubjectRow, subject_id)
        trials = [core for _, core in subject_trials(s, subject=subject)]
    base = ThresholdSet.default("ewalk")
    with threadpool_limits(1, "blas"):
        whole = tune_pairs("bo", list(Pair), trials, base, iterations=ITERATIONS, seed=2)
    kept = {Pair.SIT: ITERATIONS, Pair.STAIR_ASCENT: 2}
    with api.db() as s:
        job = TuningJobRow(
            subject_id=subject_id,
            method="bo",
            pair="all",
            params={"iterations": ITERATIONS, "seed": 2},
            status="queued",
            progress={},
        )
        s.add(job)
        s.flush()
        job_id = job.id
        for k, (pair, n) in enumerate(kept.items()):
            for row in whole.results[k].trace[:n]:
                s.add(
                    BoObservationRow(
                        job_id=job_id,
                        iteration=k * ITERATIONS + row["iteration"],
                        x=row["thresholds"],
                        y=row["j"],
                        source=row["source"],
                        pair=pair.value,
                    )
                )
    await asyncio.to_thread(run_job, api.app.state.settings, job_id)
    job_out = await _wait(api, job_id, clinician)
    assert job_out["status"] == "succeeded", job_out
    result = job_out["result"]
    assert result["thresholds"] == whole.thresholds.to_dict()
    notes = [r["notes"] for r in result["results"]]
    assert any(f"resumed after {ITERATIONS} stored" in n for n in notes[0])
    assert any("resumed after 2 stored" in n for n in notes[1])
    assert not any("resumed" in n for n in notes[2])
    for got, want in zip(result["results"], whole.results, strict=True):
        assert [r["thresholds"] for r in got["trace"]] == [r["thresholds"] for r in want.trace]
    with api.db() as s:
        rows = s.scalars(
            select(BoObservationRow)
            .where(BoObservationRow.job_id == job_id)
            .order_by(BoObservationRow.iteration)
        ).all()
        assert [o.iteration for o in rows] == list(range(1, 3 * ITERATIONS + 1))
        assert [o.pair for o in rows] == [p for p in PAIRS for _ in range(ITERATIONS)]
        history = [Observation((o.x[0], o.x[1]), o.y, o.source) for o in rows]
        assert [o.x for o in history[ITERATIONS : ITERATIONS + 2]] == [
            tuple(r["thresholds"]) for r in whole.results[1].trace[:2]
        ]
        proposed = s.scalars(
            select(ThresholdSetRow).where(ThresholdSetRow.tuning_job_id == job_id)
        ).one()
        assert proposed.document == whole.thresholds.to_dict()


async def test_single_pair_jobs_store_their_pair_on_each_observation(api: Api) -> None:
    clinician, subject_id, _ = await _subject_with_trials(api)
    started = await api.client.post(
        f"{API}/subjects/{subject_id}/tuning-jobs",
        json={"method": "bo", "pair": "W-SD", "iterations": 5, "seed": 1},
        headers=clinician,
    )
    job = await _wait(api, started.json()["id"], clinician)
    assert job["status"] == "succeeded", job
    assert set(job["progress"]) == {"iteration", "total", "j", "best_j", "best_thresholds"}
    assert {row["pair"] for row in job["trace"]} == {"W-SD/SD-W"}
    with api.db() as s:
        pairs = s.scalars(select(BoObservationRow.pair).where(BoObservationRow.job_id == job["id"]))
        assert set(pairs) == {"W-SD/SD-W"}


def _observation_pair_column(engine: Any) -> dict[str, Any] | None:
    columns = {c["name"]: c for c in inspect(engine).get_columns("bo_observations")}
    return columns.get("pair")  # type: ignore[return-value]


def test_migration_0003_adds_and_removes_the_observation_pair(settings: Settings) -> None:
    engine = make_engine(settings)
    try:
        upgrade(engine, "0002")
        at = bindparam("at", type_=UtcDateTime())
        with engine.begin() as conn:  # a job and an observation written by a 0002 server
            conn.execute(
                text(
                    "INSERT INTO subjects (code, exo_model, created_at) "
                    "VALUES ('S-1', 'ewalk', :at)"
                ).bindparams(at),
                {"at": utcnow()},
            )
            conn.execute(
                text(
                    "INSERT INTO tuning_jobs (subject_id, method, pair, params, status, progress,"
                    " label_revisions, stale, cancel_requested, created_at) VALUES ("
                    "(SELECT id FROM subjects), 'bo', 'W-SD/SD-W', '{}', 'running', '{}', '{}',"
                    " :no, :no, :at)"
                ).bindparams(at),
                {"no": False, "at": utcnow()},
            )
            conn.execute(
                text(
                    "INSERT INTO bo_observations (job_id, iteration, x, y, source) "
                    "VALUES ((SELECT id FROM tuning_jobs), 1, '[9.0, 4.0]', 0.5, 'current')"
                )
            )
        assert _observation_pair_column(engine) is None

        upgrade(engine, "0003")
        assert current_revision(engine) == "0003"
        column = _observation_pair_column(engine)
        assert column is not None
        assert column["nullable"] is True
        with engine.connect() as conn:  # old rows get the pair of their (one-pair) job
            assert conn.scalar(text("SELECT pair FROM bo_observations")) == "W-SD/SD-W"

        _downgrade(engine, "0002")
        assert current_revision(engine) == "0002"
        assert _observation_pair_column(engine) is None
        with engine.connect() as conn:
            for table in ("tuning_jobs", "bo_observations"):
                assert conn.scalar(text(f"SELECT count(*) FROM {table}")) == 1, table

        upgrade(engine, "0003")
        assert current_revision(engine) == "0003"
    finally:
        engine.dispose()
