"""Shared set-up of the personalization-run tests: a subject, a session, imported trials."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any

from sqlalchemy import select

from exotune.core.pipeline import process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial
from exotune.core.tuning import Objective
from exotune.core.types import Pair
from exotune.server.db.models import BoObservationRow, SubjectRow
from exotune.server.services.evaluation import subject_trials
from exotune.server.services.threshold_sets import base_thresholds
from exotune.server.settings import Settings

from .factories import make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .trialdata import for_subject

PAIR = Pair.STAIR_DESCENT


@cache
def outlier_trials() -> tuple[Trial, ...]:
    """Four protocol trials of a small-step-descent outlier subject (eWALK)."""
    cohort = simulate_cohort(1, seed=1, exo_model="ewalk", profile="outlier", n_trials=4)
    return tuple(t.trial for t in cohort[0][1])


def thread_pool(settings: Settings) -> Settings:
    """The test's settings with jobs in threads of this process (fast to start)."""
    return settings.model_copy(update={"job_pool": "thread", "job_workers": 2})


@dataclass
class World:
    """Who calls, and the subject, session and trials the run works on."""

    clinician: dict[str, str]
    observer: dict[str, str]
    subject_id: int
    code: str
    session_id: int
    trial_ids: list[int]


async def make_world(api: Api, n_trials: int = 3) -> World:
    """A clinician, an observer, a subject and an open session with ``n_trials`` imported
    labelled trials (each one complete once its labels are marked done)."""
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        observer = bearer(make_token(s, make_user(s, role="observer")))
        subject = make_subject(s)
        subject_id, code = subject.id, subject.code
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=clinician
    )
    assert visit.status_code == 201, visit.text
    session_id = int(visit.json()["id"])
    trial_ids = []
    for k, trial in enumerate(outlier_trials()[:n_trials]):
        text = format_trial(for_subject(trial, code))
        response = await api.client.post(
            f"{API}/sessions/{session_id}/trials/import",
            files={"file": (f"t{k}.csv", text.encode())},
            headers=clinician,
        )
        assert response.status_code == 201, response.text
        trial_ids.append(int(response.json()["trials"][0]["id"]))
    return World(clinician, observer, subject_id, code, session_id, trial_ids)


async def start_run(api: Api, world: World, **body: Any) -> dict[str, Any]:
    """Start a run on the world's session (201 expected)."""
    answer = await api.client.post(
        f"{API}/sessions/{world.session_id}/personalization-runs",
        json={"pairs": [PAIR.value], "quiet_s": 3600.0} | body,
        headers=world.clinician,
    )
    assert answer.status_code == 201, answer.text
    return dict(answer.json())


async def labels_done(api: Api, world: World, trial_id: int) -> dict[str, Any]:
    """Mark a trial's labels done as the observer (200 expected)."""
    answer = await api.client.post(f"{API}/trials/{trial_id}/labels-done", headers=world.observer)
    assert answer.status_code == 200, answer.text
    return dict(answer.json())


async def run_until(
    api: Api,
    world: World,
    run_id: int,
    done: Callable[[dict[str, Any]], bool],
    what: str,
    timeout_s: float = 300,
) -> dict[str, Any]:
    """GET the run until ``done(run)``; fail naming ``what`` after ``timeout_s``."""
    run: dict[str, Any] = {}
    for _ in range(int(timeout_s / 0.1)):
        answer = await api.client.get(
            f"{API}/personalization-runs/{run_id}", headers=world.observer
        )
        assert answer.status_code == 200, answer.text
        run = answer.json()
        if done(run):
            return run
        await asyncio.sleep(0.1)
    raise AssertionError(f"run {run_id}: {what} did not happen within {timeout_s} s: {run}")


def step_done(number: int) -> Callable[[dict[str, Any]], bool]:
    """Step ``number`` exists and its job has finished."""

    def check(run: dict[str, Any]) -> bool:
        steps = run["steps"]
        return len(steps) >= number and steps[number - 1]["job_status"] in (
            "succeeded",
            "failed",
            "cancelled",
        )

    return check


def observations(api: Api, job_id: int) -> list[BoObservationRow]:
    """A job's stored BO observations, in iteration order (detached)."""
    with api.db() as s:
        rows = list(
            s.scalars(
                select(BoObservationRow)
                .where(BoObservationRow.job_id == job_id)
                .order_by(BoObservationRow.iteration)
            )
        )
        s.expunge_all()
    return rows


def objective_on(api: Api, subject_id: int, trial_ids: list[int], pair: Pair) -> Objective:
    """The strict J the search minimizes, on these stored trials (the grown data set)."""
    with api.db() as s:
        subject = s.get_one(SubjectRow, subject_id)
        base = base_thresholds(s, subject=subject)
        loaded = subject_trials(s, subject=subject, trial_ids=trial_ids)
    processed = [process_trial(core, base) for _, core in loaded]
    return Objective(processed, pair, base, variant="strict")
