"""``OnlineRecognizer.safe_to_switch``: where a device may swap thresholds, on simulated gait."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from exotune.core.events import detect_events
from exotune.core.fsm import OnlineRecognizer
from exotune.core.sim import SimulatedTrial, draw_subject, simulate_trial
from exotune.core.types import DetectorConfig, Mode, ThresholdSet


def _simulated(exo: str, seed: int) -> SimulatedTrial:
    subject = draw_subject(
        np.random.default_rng(seed), code=f"SIM-{seed:03d}", exo_model=exo, profile="typical"
    )
    return simulate_trial(subject, np.random.default_rng(seed + 7), sample_rate_hz=100.0)


def _walk(sim: SimulatedTrial) -> tuple[list[Mode], list[bool], list[bool]]:
    """Modes, safe flags and detector stance flags after every sample."""
    base = ThresholdSet.default(sim.trial.exo_model)
    reference = detect_events(sim.trial, base.thr_band_deg, base.detector).grf_reference
    recognizer = OnlineRecognizer(
        replace(base, detector=DetectorConfig(grf_reference=reference)), 100.0
    )
    assert recognizer.safe_to_switch  # nothing is under way before the first sample
    modes, safe, stance = [], [], []
    t = sim.trial
    for time_s, angle, grf in zip(t.time_s, t.thigh_angle_deg, t.grf, strict=True):
        modes.append(recognizer.step(float(time_s), float(angle), float(grf)))
        safe.append(recognizer.safe_to_switch)
        stance.append(recognizer.detector.stance)
    return modes, safe, stance


@pytest.mark.parametrize(("exo", "seed"), [("ewalk", 3), ("autonomyo", 4)])
def test_safe_moments_are_stance_in_walk_or_seated_never_a_swing(exo: str, seed: int) -> None:
    sim = _simulated(exo, seed)
    modes, safe, stance = _walk(sim)
    time_s = sim.trial.time_s
    low, high = ThresholdSet.default(exo).thr_band_deg
    swings = list(
        zip(sim.truth.toe_offs_s.tolist(), sim.truth.heel_strikes_s.tolist(), strict=True)
    )
    safe_walk = safe_sit = 0
    for k, is_safe in enumerate(safe):
        if not is_safe:
            continue
        assert modes[k] in (Mode.WALK, Mode.SIT), (k, modes[k])
        if modes[k] is Mode.WALK:
            safe_walk += 1
            assert stance[k]
            assert sim.trial.thigh_angle_deg[k] < low
            # the physical swing of the instrumented leg, from toe-off to heel strike
            inside = [a + 0.02 < time_s[k] < b for a, b in swings]
            assert not any(inside), f"safe at {time_s[k]:.2f} s, inside a swing"
        else:
            safe_sit += 1
            assert sim.trial.thigh_angle_deg[k] > high
    assert safe_walk > 100  # the property is not trivially False
    assert safe_sit > 50


def test_stair_modes_are_never_safe() -> None:
    modes, safe, _ = _walk(_simulated("ewalk", 5))
    stairs = [k for k, m in enumerate(modes) if m in (Mode.STAIR_ASCENT, Mode.STAIR_DESCENT)]
    assert stairs
    assert not any(safe[k] for k in stairs)
