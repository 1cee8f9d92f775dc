"""Tuning jobs and threshold sets: the full path, approval rules, cancel, failure, recovery."""

from __future__ import annotations

import asyncio
from datetime import timedelta
from functools import cache
from typing import Any

import pytest
from sqlalchemy import select
from threadpoolctl import threadpool_limits

from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial
from exotune.core.tuning import tune
from exotune.core.types import ThresholdSet
from exotune.server.db.base import utcnow
from exotune.server.db.models import (
    AuditEventRow,
    BoObservationRow,
    SampleChunkRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
    TuningJobRow,
)
from exotune.server.jobs.runner import run_job
from exotune.server.services.evaluation import subject_trials
from exotune.server.settings import Settings

from .factories import PASSWORD, make_subject, make_token, make_user
from .helpers import API, Api, acknowledging_stored, bearer, serving
from .trialdata import for_subject

pytestmark = pytest.mark.anyio
CODE = "SIM-001"


@cache
def outlier_trials() -> list[Trial]:
    """Three trials of a small-step-descent outlier subject (eWALK)."""
    cohort = simulate_cohort(1, seed=1, exo_model="ewalk", profile="outlier", n_trials=3)
    assert cohort[0][0].outlier_kind == "small_step_descent"
    return [t.trial for t in cohort[0][1]]


async def _subject_with_trials(api: Api, n: int = 3) -> tuple[dict[str, str], int, list[int]]:
    """Clinician headers, a subject and ``n`` imported labelled trials of it."""
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=clinician
    )
    assert visit.status_code == 201, visit.text
    trial_ids = []
    for k, trial in enumerate(outlier_trials()[:n]):
        text = format_trial(for_subject(trial, CODE))
        response = await api.client.post(
            f"{API}/sessions/{visit.json()['id']}/trials/import",
            files={"file": (f"t{k}.csv", text.encode())},
            headers=clinician,
        )
        assert response.status_code == 201, response.text
        trial_ids.append(response.json()["trials"][0]["id"])
    return clinician, subject_id, trial_ids


async def _wait(api: Api, job_id: int, headers: dict[str, str]) -> dict[str, Any]:
    for _ in range(300):
        response = await api.client.get(f"{API}/tuning-jobs/{job_id}", headers=headers)
        assert response.status_code == 200, response.text
        if response.json()["status"] in ("succeeded", "failed", "cancelled"):
            return dict(response.json())
        await asyncio.sleep(0.1)
    raise AssertionError(f"job {job_id} did not finish in 30 s")


async def _approve(
    api: Api, set_id: int, headers: dict[str, str], *, etag: str | None, password: str = PASSWORD
) -> Any:
    extra = {} if etag is None else {"If-Match": etag}
    return await api.client.post(
        f"{API}/threshold-sets/{set_id}/approve",
        json={"password": password, "meaning": "approved for use"}
        | acknowledging_stored(api, set_id),
        headers=headers | extra,
    )


async def _etag(api: Api, subject_id: int, headers: dict[str, str]) -> str:
    response = await api.client.get(f"{API}/subjects/{subject_id}/threshold-sets", headers=headers)
    assert response.status_code == 200
    return response.headers["ETag"]


async def test_bo_job_to_approved_set(api: Api) -> None:
    clinician, subject_id, _trials = await _subject_with_trials(api)
    manual = await api.client.post(
        f"{API}/subjects/{subject_id}/threshold-sets",
        json={"thresholds": {"W-SD": 9.0}},
        headers=clinician,
    )
    assert manual.status_code == 201, manual.text
    approved = await _approve(api, manual.json()["id"], clinician, etag='"1"')
    assert approved.status_code == 200, approved.text

    started = await api.client.post(
        f"{API}/subjects/{subject_id}/tuning-jobs",
        json={"method": "bo", "pair": "W-SD", "iterations": 8, "seed": 1},
        headers=clinician,
    )
    assert started.status_code == 202, started.text
    assert started.json()["status"] in ("queued", "running")
    job = await _wait(api, started.json()["id"], clinician)
    assert job["status"] == "succeeded", job
    assert len(job["trace"]) == 8
    assert job["result"]["after"]["overall"]["accuracy"] >= 99.0
    assert job["stale"] is False
    with api.db() as s:
        stored = s.scalars(
            select(BoObservationRow).where(BoObservationRow.job_id == job["id"])
        ).all()
        assert len(stored) == 8

    listed = await api.client.get(f"{API}/subjects/{subject_id}/threshold-sets", headers=clinician)
    assert listed.headers["ETag"] == '"2"'
    newest = listed.json()[0]
    assert (newest["status"], newest["source_method"], newest["tuning_job_id"]) == (
        "proposed",
        "bo",
        job["id"],
    )
    assert (
        newest["metrics"]["after_overall_accuracy"] >= newest["metrics"]["before_overall_accuracy"]
    )
    # Offered on unseen trials: it approves with no acknowledgement, as before.
    assert (newest["metrics"]["offered"], newest["metrics"]["approve_despite"]) == (True, [])

    done = await _approve(api, newest["id"], clinician, etag=listed.headers["ETag"])
    assert done.status_code == 200, done.text
    assert done.json()["status"] == "approved"
    assert done.json()["meaning"] == "approved for use"
    statuses = {
        row["version"]: row["status"]
        for row in (
            await api.client.get(f"{API}/subjects/{subject_id}/threshold-sets", headers=clinician)
        ).json()
    }
    assert statuses == {1: "superseded", 2: "approved"}
    with api.db() as s:
        actions = {(e.actor, e.action) for e in s.scalars(select(AuditEventRow))}
    assert ("system", "tuning_job.succeeded") in actions
    assert ("system", "threshold_set.proposed") in actions
    assert any(action == "threshold_set.approved" for _, action in actions)

    # editing a label the job used marks its result stale ...
    labels = await api.client.get(f"{API}/trials/{_trials[0]}/labels", headers=clinician)
    last = labels.json()[-1]
    edited = await api.client.patch(
        f"{API}/labels/{last['id']}", json={"t_s": 1.0}, headers=clinician
    )
    assert edited.status_code == 200, edited.text
    again = await api.client.get(f"{API}/tuning-jobs/{job['id']}", headers=clinician)
    assert again.json()["stale"] is True
    listed = await api.client.get(f"{API}/subjects/{subject_id}/tuning-jobs", headers=clinician)
    assert [j["stale"] for j in listed.json() if j["id"] == job["id"]] == [True]

    # ... and moving it back to where the job read it does not (issue 20 #4): by content
    back = await api.client.patch(
        f"{API}/labels/{last['id']}",
        json={"t_s": last["pressed_t_s"], "latency_correction_s": last["latency_correction_s"]},
        headers=clinician,
    )
    assert back.status_code == 200, back.text
    assert back.json()["corrected_t_s"] == pytest.approx(last["corrected_t_s"], abs=1e-9)
    with api.db() as s:
        assert s.get_one(TrialRow, _trials[0]).label_revision > 1  # the revision moved on
    again = await api.client.get(f"{API}/tuning-jobs/{job['id']}", headers=clinician)
    assert again.json()["stale"] is False
    listed = await api.client.get(f"{API}/subjects/{subject_id}/tuning-jobs", headers=clinician)
    assert [j["stale"] for j in listed.json() if j["id"] == job["id"]] == [False]

    events = await api.client.get(f"{API}/tuning-jobs/{job['id']}/events", headers=clinician)
    assert events.headers["content-type"].startswith("text/event-stream")
    assert "event: progress" in events.text
    assert "event: done" in events.text


async def test_approval_rules(api: Api) -> None:
    with api.db() as s:
        user = make_user(s, role="clinician")
        clinician = bearer(make_token(s, user))
        subject_id = make_subject(s).id
    url = f"{API}/subjects/{subject_id}/threshold-sets"
    out_of_omega = await api.client.post(url, json={"thresholds": {"W-SA": 500}}, headers=clinician)
    assert out_of_omega.status_code == 422
    assert "W-SA" in out_of_omega.json()["detail"]
    unknown = await api.client.post(url, json={"thresholds": {"X-Y": 1}}, headers=clinician)
    assert unknown.status_code == 422

    first = (await api.client.post(url, json={"thresholds": {"W-S": 20}}, headers=clinician)).json()
    assert first["version"] == 1
    assert first["status"] == "proposed"
    wrong = await _approve(api, first["id"], clinician, etag='"1"', password="not it")
    assert wrong.status_code == 403
    missing = await _approve(api, first["id"], clinician, etag=None)
    assert missing.status_code == 428
    second = (
        await api.client.post(url, json={"thresholds": {"W-S": 21}}, headers=clinician)
    ).json()
    stale = await _approve(api, first["id"], clinician, etag='"1"')
    assert stale.status_code == 412
    assert "newer set" in stale.json()["detail"]
    hidden = await api.client.post(  # a reason that displays as something else (issue 17 low)
        f"{API}/threshold-sets/{first['id']}/reject",
        json={"reason": "fine\u202e\u0007 gnorw"},
        headers=clinician,
    )
    assert hidden.status_code == 422
    assert "invisible control character U+202E" in hidden.json()["detail"]
    rejected = await api.client.post(
        f"{API}/threshold-sets/{first['id']}/reject", json={"reason": "too low"}, headers=clinician
    )
    assert rejected.status_code == 200
    assert rejected.json()["status"] == "rejected"
    not_proposed = await _approve(api, first["id"], clinician, etag='"2"')
    assert not_proposed.status_code == 409
    ok = await _approve(api, second["id"], clinician, etag="2")
    assert ok.status_code == 200
    assert ok.json()["decided_by"] == user.id
    with api.db() as s:
        actions = [e.action for e in s.scalars(select(AuditEventRow).order_by(AuditEventRow.id))]
        row = s.get_one(ThresholdSetRow, second["id"])
        assert row.status == "approved"
    assert "threshold_set.approval_refused" in actions
    assert actions[-1] == "threshold_set.approved"


async def test_sets_and_jobs_name_their_users_by_email(api: Api) -> None:
    """An observer (who cannot list users) sees who proposed, decided and started, by email."""
    with api.db() as s:
        proposer = make_user(s, role="clinician", email="proposer@clinic.example")
        decider = make_user(s, role="clinician", email="decider@clinic.example")
        proposing, deciding = bearer(make_token(s, proposer)), bearer(make_token(s, decider))
        observer = bearer(make_token(s, make_user(s, role="observer")))
        subject_id = make_subject(s).id
        job = TuningJobRow(
            subject_id=subject_id, method="bo", pair="W-SD", status="queued", created_by=decider.id
        )
        system_job = TuningJobRow(subject_id=subject_id, method="sba", pair="W-S", status="queued")
        s.add_all([job, system_job])
        s.flush()
        job_id, system_job_id = job.id, system_job.id
    url = f"{API}/subjects/{subject_id}/threshold-sets"
    first = await api.client.post(url, json={"thresholds": {"W-S": 20}}, headers=proposing)
    assert first.status_code == 201, first.text
    assert (first.json()["created_by_email"], first.json()["decided_by_email"]) == (
        "proposer@clinic.example",
        None,
    )
    rejected = await api.client.post(
        f"{API}/threshold-sets/{first.json()['id']}/reject",
        json={"reason": "too low"},
        headers=deciding,
    )
    assert rejected.json()["decided_by_email"] == "decider@clinic.example"
    second = await api.client.post(url, json={"thresholds": {"W-S": 21}}, headers=proposing)
    approved = await _approve(api, second.json()["id"], deciding, etag='"2"')
    assert approved.status_code == 200, approved.text
    assert approved.json()["decided_by_email"] == "decider@clinic.example"

    listed = (await api.client.get(url, headers=observer)).json()
    assert [
        (
            r["version"],
            r["created_by"],
            r["created_by_email"],
            r["decided_by"],
            r["decided_by_email"],
        )
        for r in listed
    ] == [
        (2, proposer.id, "proposer@clinic.example", decider.id, "decider@clinic.example"),
        (1, proposer.id, "proposer@clinic.example", decider.id, "decider@clinic.example"),
    ]

    shown = await api.client.get(f"{API}/tuning-jobs/{job_id}", headers=observer)
    assert shown.json()["created_by_email"] == "decider@clinic.example"
    jobs = await api.client.get(f"{API}/subjects/{subject_id}/tuning-jobs", headers=observer)
    assert {j["id"]: j["created_by_email"] for j in jobs.json()} == {
        job_id: "decider@clinic.example",
        system_job_id: None,
    }
    cancelled = await api.client.post(f"{API}/tuning-jobs/{job_id}/cancel", headers=deciding)
    assert cancelled.json()["created_by_email"] == "decider@clinic.example"


async def test_job_input_checks_cancel_and_failure(api: Api) -> None:
    clinician, subject_id, trials = await _subject_with_trials(api, n=1)
    url = f"{API}/subjects/{subject_id}/tuning-jobs"
    for body in (
        {"method": "magic", "pair": "W-SD"},
        {"method": "bo", "pair": "X-Y"},
        {"method": "bo", "pair": "W-SD", "train_trial_ids": [trials[0] + 999]},
    ):
        response = await api.client.post(url, json=body, headers=clinician)
        assert response.status_code == 422, (body, response.text)
    with api.db() as s:
        empty = make_subject(s).id
    none = await api.client.post(
        f"{API}/subjects/{empty}/tuning-jobs",
        json={"method": "bo", "pair": "W-S"},
        headers=clinician,
    )
    assert none.status_code == 422
    assert "no labelled trials" in none.json()["detail"]

    failed = await api.client.post(url, json={"method": "sba", "pair": "W-SD"}, headers=clinician)
    assert failed.status_code == 202
    job = await _wait(api, failed.json()["id"], clinician)
    assert job["status"] == "failed"
    assert "at least 2" in job["error"]

    with api.db() as s:
        queued = TuningJobRow(subject_id=subject_id, method="bo", pair="W-SD", status="queued")
        s.add(queued)
        s.flush()
        queued_id = queued.id
    cancelled = await api.client.post(f"{API}/tuning-jobs/{queued_id}/cancel", headers=clinician)
    assert cancelled.status_code == 200
    assert cancelled.json()["status"] == "cancelled"
    again = await api.client.post(f"{API}/tuning-jobs/{queued_id}/cancel", headers=clinician)
    assert again.status_code == 409


async def test_a_trial_missing_chunks_is_not_tuned_on(api: Api) -> None:
    """Its samples would join across the gap: chosen, it is refused; by default, left out."""
    clinician, subject_id, trials = await _subject_with_trials(api, n=3)
    gappy = trials[2]
    with api.db() as s:  # chunks 1 … 2³¹ - 2 never arrived (the highest seq a device may use)
        chunks = s.scalars(select(SampleChunkRow).where(SampleChunkRow.trial_id == gappy)).all()
        assert len(chunks) >= 3
        s.delete(next(c for c in chunks if c.seq == 1))
        max(chunks, key=lambda c: c.seq).seq = 2**31 - 1
    url = f"{API}/subjects/{subject_id}/tuning-jobs"
    chosen = await api.client.post(
        url,
        json={
            "method": "sba",
            "pair": "W-SD",
            "train_trial_ids": trials[:1],
            "eval_trial_ids": [gappy],
        },
        headers=clinician,
    )
    assert chosen.status_code == 422
    assert chosen.json()["detail"] == (
        f"Trials [{gappy}] are missing chunks: tuning needs every chunk (the trial page lists "
        "the missing ones; tune once the device has sent them)."
    )
    with api.db() as s:
        assert s.scalars(select(TuningJobRow)).all() == []
        subject = s.get_one(SubjectRow, subject_id)
        assert [row.id for row, _ in subject_trials(s, subject=subject)] == trials[:2]

    default = await api.client.post(url, json={"method": "sba", "pair": "W-SD"}, headers=clinician)
    assert default.status_code == 202, default.text
    job = await _wait(api, default.json()["id"], clinician)
    assert job["status"] == "succeeded", job["error"]
    assert sorted(job["label_revisions"]) == sorted(str(t) for t in trials[:2])

    with api.db() as s:  # every labelled trial with a gap: nothing to tune on
        for trial_id in trials[:2]:
            first = s.scalars(
                select(SampleChunkRow).where(
                    SampleChunkRow.trial_id == trial_id, SampleChunkRow.seq == 1
                )
            ).one()
            s.delete(first)
    none = await api.client.post(url, json={"method": "sba", "pair": "W-SD"}, headers=clinician)
    assert none.status_code == 422
    assert none.json()["detail"] == (
        "Every labelled trial of subject SIM-001 is missing chunks: tuning needs a trial with "
        "every chunk."
    )


async def test_a_chosen_trial_that_loses_a_chunk_before_the_job_runs_fails_it_clearly(
    api: Api,
) -> None:
    _, subject_id, trials = await _subject_with_trials(api, n=2)
    with api.db() as s:  # queued, not submitted: it runs below, after the gap appeared
        job = TuningJobRow(
            subject_id=subject_id,
            method="sba",
            pair="W-SD",
            params={"train_trial_ids": trials[:1], "eval_trial_ids": trials[1:]},
            status="queued",
            progress={},
        )
        s.add(job)
        s.flush()
        job_id = job.id
        chunk = s.scalars(
            select(SampleChunkRow).where(
                SampleChunkRow.trial_id == trials[1], SampleChunkRow.seq == 1
            )
        ).one()
        s.delete(chunk)
    await asyncio.to_thread(run_job, api.app.state.settings, job_id)
    with api.db() as s:
        failed = s.get_one(TuningJobRow, job_id)
        assert (failed.status, failed.error) == (
            "failed",
            f"Tuning cannot run: trial {trials[1]} of the job is missing chunks now.",
        )
        assert s.scalars(select(ThresholdSetRow)).all() == []


async def test_startup_requeues_a_stale_running_bo_job_and_it_resumes(settings: Settings) -> None:
    async with serving(settings) as api:
        clinician, subject_id, trial_ids = await _subject_with_trials(api)
        with api.db() as s:
            subject = s.get_one(SubjectRow, subject_id)
            trials = [core for _, core in subject_trials(s, subject=subject)]
        # The first three evaluations of the run that was interrupted, computed for real.
        calls = {"n": 0}

        def after_three() -> bool:
            calls["n"] += 1
            return calls["n"] > 3

        with threadpool_limits(1, "blas"):
            part = tune(
                "bo",
                "W-SD",
                trials,
                ThresholdSet.default("ewalk"),
                iterations=8,
                should_stop=after_three,
            )
        assert part.evaluations == 3
        old = utcnow() - timedelta(seconds=settings.job_stale_s + 5)
        with api.db() as s:
            job = TuningJobRow(
                subject_id=subject_id,
                method="bo",
                pair="W-SD/SD-W",
                params={"iterations": 8, "seed": 0},
                status="running",
                started_at=old,
                heartbeat_at=old,
            )
            s.add(job)
            s.flush()
            job_id = job.id
            for k, row in enumerate(part.trace, start=1):
                s.add(
                    BoObservationRow(
                        job_id=job_id,
                        iteration=k,
                        x=row["thresholds"],
                        y=row["j"],
                        source=row["source"],
                    )
                )
    async with serving(settings) as api:  # the "restart"
        job = await _wait(api, job_id, clinician)
        assert job["status"] == "succeeded", job
        assert any("resumed after 3 stored evaluation" in n for n in job["result"]["notes"])
        assert job["result"]["evaluations"] == 8
        with api.db() as s:
            stored = s.scalars(
                select(BoObservationRow)
                .where(BoObservationRow.job_id == job_id)
                .order_by(BoObservationRow.iteration)
            ).all()
            assert [o.iteration for o in stored] == list(range(1, 9))
            assert [o.x for o in stored[:3]] == [r["thresholds"] for r in part.trace]
            actions = s.scalars(
                select(AuditEventRow.action).where(AuditEventRow.entity_type == "tuning_job")
            ).all()
            assert "tuning_job.requeued" in actions
