"""A session with a run, its candidate and a simulated trial to stream (shadow, scoreboard).

The run, its step and its candidate are rows written here (the runs REST is another
module's); the trial is the simulator's second profile (``outlier``, seed 11: a subject with
low stair flexion, whose W-SA Table I misses), cut into 1 s chunks as a device sends them.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from exotune.core.fsm import replay
from exotune.core.pipeline import process_trial
from exotune.core.shadow import ShadowConfig, calibrated_reference, with_reference
from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.types import MODES, ThresholdSet, Transition
from exotune.server.db.models import (
    PersonalizationRunRow,
    PersonalizationStepRow,
    ThresholdSetRow,
    TrialRow,
    VisitSessionRow,
)

from .factories import PASSWORD, make_device, make_subject, make_token, make_user
from .helpers import API, Api, bearer

T0_S = 1000.0
CHUNK = 100  # samples: 1 s at the simulator's 100 Hz
TABLE_I = ThresholdSet.default("ewalk")
#: Offered on the trial: it detects the low stair ascent Table I misses.
GOOD = TABLE_I.with_values({Transition.W_SA: 35.0, Transition.SA_W: 33.0})
#: Worse on the trial: a W-SD threshold so low that level steps look like stair descent.
BAD = TABLE_I.with_values({Transition.W_SD: 3.0})


@cache
def simulated() -> Trial:
    """The trial to stream (100 Hz, every sample labelled by the simulated observer)."""
    cohort = simulate_cohort(1, seed=11, exo_model="ewalk", profile="outlier", n_trials=1)
    return cohort[0][1][0].trial


def chunk_bodies(trial: Trial | None = None) -> list[dict[str, Any]]:
    """The trial as JSON chunks of ``CHUNK`` samples from ``T0_S``."""
    trial = trial or simulated()
    out = []
    for seq, start in enumerate(range(0, len(trial), CHUNK)):
        part = slice(start, start + CHUNK)
        out.append(
            {
                "t0": T0_S + seq * CHUNK / trial.sample_rate_hz,
                "sample_rate_hz": trial.sample_rate_hz,
                "thigh_angle_deg": trial.thigh_angle_deg[part].tolist(),
                "grf": trial.grf[part].tolist(),
            }
        )
    return out


def stored(trial: Trial | None = None, *, with_mode: bool = True) -> Trial:
    """The trial as the server stores it: float32 values, times t0 + i / rate per chunk."""
    trial = trial or simulated()
    bodies = chunk_bodies(trial)
    time_s = np.concatenate(
        [b["t0"] + np.arange(len(b["grf"]), dtype=np.float64) / b["sample_rate_hz"] for b in bodies]
    )

    def f32(values: np.ndarray) -> np.ndarray:
        return values.astype(np.float32).astype(np.float64)

    return Trial(
        time_s=time_s,
        thigh_angle_deg=f32(trial.thigh_angle_deg),
        grf=f32(trial.grf),
        mode=trial.mode if with_mode else None,
        metadata={"sample_rate_hz": repr(trial.sample_rate_hz)},
    )


def label_bodies(trial: Trial | None = None) -> list[dict[str, Any]]:
    """One label at the first sample and one at every labelled change (no latency)."""
    trial = trial or simulated()
    assert trial.mode is not None
    times = stored(trial).time_s
    first = {"t_s": float(times[0]), "mode": MODES[int(trial.mode[0])].value, "client_id": "l-0"}
    assert (trial.mode >= 0).all()  # the simulated observer labels every sample
    changes = [
        {"t_s": float(times[i]), "mode": MODES[int(trial.mode[i])].value, "client_id": f"l-{k}"}
        for k, i in enumerate((np.flatnonzero(np.diff(trial.mode)) + 1).tolist(), start=1)
    ]
    return [first, *changes]


def modes_of_labels(time_s: np.ndarray, labels: list[dict[str, Any]]) -> np.ndarray:
    """Mode codes per sample: each label from its time until the next (the labels' meaning)."""
    ordered = sorted(labels, key=lambda b: b["t_s"])
    codes = np.full(len(time_s), -1, dtype=np.int8)
    for label in ordered:
        codes[time_s >= label["t_s"] - 1e-9] = MODES.index(label["mode"])
    return codes


def shadow_modes(thresholds: ThresholdSet, trial: Trial | None = None) -> list[str]:
    """The offline replay of the whole stored trial with the replay's frozen GRF reference."""
    whole = stored(trial)
    reference = calibrated_reference(
        whole.time_s, whole.grf, thresholds.detector, ShadowConfig().calibration_s
    )
    assert reference is not None
    effective = with_reference(thresholds, reference)
    codes = replay(process_trial(whole, effective).events, effective).mode_per_sample()
    return [MODES[int(c)].value for c in codes]


@dataclass(frozen=True)
class World:
    """Who and what the tests use."""

    subject_id: int
    session_id: int
    trial_id: int
    run_id: int
    candidate_id: int | None
    device: dict[str, str]
    clinician: dict[str, str]
    signer: dict[str, str]


def make_world(
    s: Session,
    *,
    candidate: ThresholdSet | None = GOOD,
    run_status: str = "active",
    trained_on_trial: bool = False,
) -> World:
    """A subject, a session on a device, a recording trial, a run and its step's candidate."""
    subject = make_subject(s)
    proposer = make_user(s, role="clinician")
    signer = make_user(s, role="clinician")
    device, device_token = make_device(s)
    visit = VisitSessionRow(subject_id=subject.id, device_id=device.id, created_by=proposer.id)
    s.add(visit)
    s.flush()
    trial = TrialRow(session_id=visit.id, number=1, status="recording")
    s.add(trial)
    s.flush()
    run = PersonalizationRunRow(
        session_id=visit.id,
        subject_id=subject.id,
        method="bo",
        pairs=["W-S/S-W", "W-SA/SA-W", "W-SD/SD-W"],
        budget_per_pair=30,
        step_iterations=10,
        quiet_s=20.0,
        status=run_status,
        end_reason=None if run_status == "active" else "stopped",
        created_by=proposer.id,
    )
    s.add(run)
    s.flush()
    candidate_id = None
    if candidate is not None:
        set_row = ThresholdSetRow(
            subject_id=subject.id,
            version=1,
            status="proposed",
            document=candidate.to_dict(),
            source_method="bo",
            metrics={},
            created_by=proposer.id,
        )
        s.add(set_row)
        s.flush()
        candidate_id = set_row.id
        s.add(
            PersonalizationStepRow(
                run_id=run.id,
                number=1,
                trial_ids=[trial.id] if trained_on_trial else [],
                threshold_set_id=set_row.id,
            )
        )
        run.candidate_set_id = set_row.id
        s.flush()
    return World(
        subject.id,
        visit.id,
        trial.id,
        run.id,
        candidate_id,
        bearer(device_token),
        bearer(make_token(s, proposer)),
        bearer(make_token(s, signer)),
    )


def add_step(s: Session, world: World, thresholds: ThresholdSet, *, trained_on_trial: bool) -> int:
    """The run's next step proposing ``thresholds`` as the subject's next version, which
    becomes the run's candidate (as the runner's ``step_succeeded``); its set's id."""
    run = s.get_one(PersonalizationRunRow, world.run_id)
    first = s.get_one(ThresholdSetRow, world.candidate_id) if world.candidate_id else None
    number = 1 + len(
        s.scalars(
            select(PersonalizationStepRow.id).where(PersonalizationStepRow.run_id == run.id)
        ).all()
    )
    version = 1 + len(
        s.scalars(
            select(ThresholdSetRow.id).where(ThresholdSetRow.subject_id == run.subject_id)
        ).all()
    )
    set_row = ThresholdSetRow(
        subject_id=run.subject_id,
        version=version,
        status="proposed",
        document=thresholds.to_dict(),
        source_method="bo",
        metrics={},
        created_by=first.created_by if first is not None else run.created_by,
    )
    s.add(set_row)
    s.flush()
    s.add(
        PersonalizationStepRow(
            run_id=run.id,
            number=number,
            trial_ids=[world.trial_id] if trained_on_trial else [],
            threshold_set_id=set_row.id,
        )
    )
    run.candidate_set_id = set_row.id
    s.flush()
    return set_row.id


def unthrottled(settings: Any) -> Any:
    """The settings with the per-device chunk rate lifted: the tests stream a trial at once."""
    return settings.model_copy(update={"ingest_max_chunks_per_s_per_device": 100_000})


def wait_until_idle(app: Any, *, limit_s: float = 120.0) -> None:
    """Wait until the app's shadow worker has replayed every queued chunk."""
    deadline = time.monotonic() + limit_s
    while not app.state.shadow.idle():
        assert time.monotonic() < deadline, "the shadow worker never caught up"
        time.sleep(0.02)


async def record(api: Api, world: World, labels: list[dict[str, Any]] | None = None) -> None:
    """Stream the world's trial through the device API, label it (``label_bodies`` unless
    ``labels`` is given) and stop it; return once the server's background work is done."""
    for seq, body in enumerate(chunk_bodies()):
        url = f"{API}/device/trials/{world.trial_id}/chunks/{seq}"
        answer = await api.client.put(url, json=body, headers=world.device)
        assert answer.status_code == 201, answer.text
    for label in labels if labels is not None else label_bodies():
        url = f"{API}/trials/{world.trial_id}/labels"
        answer = await api.client.post(url, json=label, headers=world.clinician)
        assert answer.status_code == 201, answer.text
    stopped = await api.client.post(f"{API}/trials/{world.trial_id}/stop", headers=world.clinician)
    assert stopped.status_code == 200, stopped.text
    await asyncio.to_thread(wait_until_idle, api.app)


async def approve(
    api: Api, world: World, despite: list[str] | None, set_id: int | None = None, version: int = 1
) -> Any:
    """Approve the world's candidate (or ``set_id``) as its signer, naming ``approve_despite``
    when given; the response. ``version``: the If-Match (the subject's newest version)."""
    body: dict[str, Any] = {"password": PASSWORD, "meaning": "approved for use"}
    if despite is not None:
        body["approve_despite"] = despite
    return await api.client.post(
        f"{API}/threshold-sets/{set_id or world.candidate_id}/approve",
        json=body,
        headers=world.signer | {"If-Match": f'"{version}"'},
    )


def own_despite(api: Api, set_id: int) -> list[str]:
    """The set's own verdict's phrases (judged by a refused attempt, which keeps them)."""
    with api.db() as s:
        return list(s.get_one(ThresholdSetRow, set_id).metrics.get("approve_despite") or [])
