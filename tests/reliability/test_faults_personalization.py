"""A personalization run survives SIGKILL of the server in the middle of a step.

``exotune serve`` as a process of its own (``_faults_support.ServerProcess``), killed while
the step's BO job runs in its worker process: the next server re-queues the job once its
heartbeat is stale, the job resumes from its stored evaluations (none is evaluated twice),
the run's candidate comes from it, and the next step is numbered 2 and continues from it.
"""

from __future__ import annotations

import os
import signal
from pathlib import Path
from typing import Any

import httpx
import pytest

from api.personalization_world import PAIR, outlier_trials
from api.trialdata import for_subject
from exotune.core.trialio import format_trial
from exotune.server.settings import Settings

from ._faults_support import API, Clinic, ok, running_clinic, wait_for

pytestmark = pytest.mark.serial
ITERATIONS = 40
CODE = "S-REL-RUN"


def _import(http: httpx.Client, session_id: int, k: int) -> int:
    text = format_trial(for_subject(outlier_trials()[k], CODE))
    answer = http.post(
        f"{API}/sessions/{session_id}/trials/import", files={"file": (f"t{k}.csv", text.encode())}
    )
    return int(ok(answer)["trials"][0]["id"])


def _descendants(pid: int) -> list[int]:
    """The processes ``pid`` started, and theirs (the job pool's workers)."""
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        children = (task / "children").read_text().split() if (task / "children").exists() else []
        for child in map(int, children):
            found += [child, *_descendants(child)]
    return found


def _power_cut(clinic: Clinic) -> None:
    """SIGKILL the server and its job workers at once, as a power cut stops them."""
    assert clinic.server.process is not None
    workers = _descendants(clinic.server.process.pid)
    clinic.server.kill()
    for pid in workers:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _run(clinic: Clinic, run_id: int) -> dict[str, Any]:
    with clinic.client() as http:
        return dict(ok(http.get(f"{API}/personalization-runs/{run_id}")))


def _trace(clinic: Clinic, job_id: int) -> list[dict[str, Any]]:
    with clinic.client() as http:
        return list(ok(http.get(f"{API}/tuning-jobs/{job_id}"))["trace"])


def test_sigkill_during_a_step_resumes_it_and_the_run_goes_on(settings: Settings) -> None:
    with running_clinic(settings, EXOTUNE_JOB_STALE_S="2") as clinic:
        with clinic.client() as http:
            subject = ok(http.post(f"{API}/subjects", json={"code": CODE, "exo_model": "ewalk"}))
            visit = ok(http.post(f"{API}/sessions", json={"subject_id": subject["id"]}))
            t1, t2 = (_import(http, visit["id"], k) for k in range(2))
            body = {
                "pairs": [PAIR.value],
                "step_iterations": ITERATIONS,
                "budget_per_pair": ITERATIONS + 10,
                "quiet_s": 3600,
            }
            run = ok(http.post(f"{API}/sessions/{visit['id']}/personalization-runs", json=body))
            ok(http.post(f"{API}/trials/{t1}/labels-done"))

        def mid_step() -> bool:
            steps = _run(clinic, run["id"])["steps"]
            if not steps:
                return False
            assert steps[0]["job_status"] in ("queued", "running"), steps[0]
            return len(_trace(clinic, steps[0]["job_id"])) >= 3

        wait_for(mid_step, 120, "three stored evaluations of step 1")
        job_id = _run(clinic, run["id"])["steps"][0]["job_id"]
        _power_cut(clinic)
        clinic.server.start()
        kept = len(_trace(clinic, job_id))
        assert 3 <= kept < ITERATIONS

        def step_finished(number: int) -> bool:
            steps = _run(clinic, run["id"])["steps"]
            return len(steps) >= number and steps[number - 1]["job_status"] not in (
                "queued",
                "running",
            )

        wait_for(lambda: step_finished(1), 180, "the resumed step 1")
        shown = _run(clinic, run["id"])
        assert shown["steps"][0]["job_status"] == "succeeded", shown["steps"][0]
        trace = _trace(clinic, job_id)
        assert [row["iteration"] for row in trace] == list(range(1, ITERATIONS + 1))
        assert shown["candidate"] is not None
        assert shown["candidate"]["step"] == 1

        with clinic.client() as http:
            ok(http.post(f"{API}/trials/{t2}/labels-done"))
        wait_for(lambda: step_finished(2), 180, "step 2")
        shown = _run(clinic, run["id"])
        two = shown["steps"][1]
        assert (two["number"], two["trial_ids"], two["job_status"]) == (2, [t1, t2], "succeeded")
        earlier = [row for row in _trace(clinic, two["job_id"]) if row["source"] == "earlier"]
        assert [row["thresholds"] for row in earlier[:ITERATIONS]] == [
            row["thresholds"] for row in trace
        ]
        assert two["evaluations"] == {PAIR.value: ITERATIONS + 10}
        assert (shown["status"], shown["end_reason"]) == ("ended", "budget")
        clinic.verify_audit()
