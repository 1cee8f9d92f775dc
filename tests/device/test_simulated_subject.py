"""``device simulate --subject``: the device runs thresholds tuned for the person it simulates.

The demo (``serve --demo``) tunes W-SA/SA-W of SIM-004, a low-stair-flexion outlier of the
seed-0 mixed eWalk cohort, and the README's recipe streams ``--subject SIM-004``. Thresholds
tuned on SIM-004's five trials must work on the new trials the simulator walks, as the
device's online FSM runs them; the simulator's own subject (no ``--subject``) is someone else.
"""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np

from exotune.core.fsm import OnlineRecognizer
from exotune.core.pipeline import process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial, gt_transitions
from exotune.core.tuning import tune
from exotune.core.types import DetectorConfig, Mode, Pair, ThresholdSet
from exotune.device.sources import simulated_source

BASE = ThresholdSet.default("ewalk")


def _walked(**options: object) -> tuple[Trial, float]:
    seen: list[Trial] = []
    source = simulated_source(
        exo_model="ewalk", seed=0, n_trials=1, realtime=False,
        on_trial=lambda _i, trial: seen.append(trial), **options,  # type: ignore[arg-type]
    )  # fmt: skip
    for _ in source.samples(threading.Event()):
        pass
    assert source.grf_reference is not None
    return seen[0], source.grf_reference


def _device_switches(trial: Trial, thresholds: ThresholdSet, grf_reference: float) -> list:
    """(time, from, to) of every switch of the online FSM, as the device runs it."""
    th = replace(thresholds, detector=DetectorConfig(grf_reference=grf_reference))
    recognizer = OnlineRecognizer(th, trial.sample_rate_hz)
    out, mode = [], Mode.WALK
    for t, a, g in zip(trial.time_s, trial.thigh_angle_deg, trial.grf, strict=True):
        new = recognizer.step(float(t), float(a), float(g))
        if new is not mode:
            out.append((float(t), mode, new))
            mode = new
    return out


def test_thresholds_tuned_for_sim_004_drive_the_device_simulating_sim_004() -> None:
    ((subject, sims),) = [
        c for c in simulate_cohort(4, seed=0, exo_model="ewalk", profile="mixed")
        if c[0].code == "SIM-004"
    ]  # fmt: skip
    assert subject.outlier_kind == "low_stair_flexion"
    trials = [process_trial(s.trial, BASE) for s in sims]
    tuned = tune("bo", Pair.STAIR_ASCENT, trials, BASE, iterations=30, seed=0).thresholds

    walked, reference = _walked(profile="mixed", subject_code="SIM-004")
    assert walked.metadata["subject"] == "SIM-004"
    assert walked.mode is not None
    labels = gt_transitions(walked.mode, walked.time_s)
    assert len(labels) == 6
    # The device with the defaults misses the subject's stair ascent; with its thresholds
    # every switch is one of its six transitions, in order, each within a stride of its label.
    assert len(_device_switches(walked, BASE, reference)) == 4
    switches = _device_switches(walked, tuned, reference)
    assert [(a, b) for _, a, b in switches] == [
        (g.transition.source, g.transition.target) for g in labels
    ]
    delays = np.array([t for t, _, _ in switches]) - np.array([g.time_s for g in labels])
    assert np.all((delays > -1.0) & (delays < 1.2)), delays

    # The simulator's own outlier (no --subject, seed 0) is another person: a misaligned
    # subject whose every MHF lies above the tuned SA-W. The device stays in stair ascent.
    other, other_reference = _walked(profile="outlier")
    assert other.metadata.get("outlier_kind") == "misaligned"
    assert [(a, b) for _, a, b in _device_switches(other, tuned, other_reference)] == [
        (Mode.WALK, Mode.STAIR_ASCENT)
    ]
