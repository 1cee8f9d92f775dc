"""Tuning proven on gait the simulator did not make: published mean curves (reference_gait.py).

Subjects who climb shallow stairs (Reznick et al. 2021: 20°, 25°, 30°) lift the thigh to
39–46° — below Table I's W-SA of 50.52°, so the defaults miss every stair ascent, as they did
for the prosthesis user of issue 16. What tuning proposes for them must lift the pair on
trials it did not train on, add no false switch there, and sit between the subject's own
walking and stair MHFs with a margin on both sides — not on the edge of J's flat minimum next
to the lowest stair swing (issue 16: SA-W = 41.5° against stair MHFs of 40.9–41.5°).
"""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from exotune.core.events import EventKind
from exotune.core.pipeline import ProcessedTrial, process_trial
from exotune.core.tuning import tune
from exotune.core.types import Mode, Pair, ThresholdSet, Transition
from reference_gait import reference_trial

BASE = ThresholdSet.default("ewalk")
SA = Mode.STAIR_ASCENT.code


def subject(incline: int) -> list[ProcessedTrial]:
    """Five protocol trials of one subject climbing ``incline``° stairs."""
    return [
        process_trial(reference_trial(100 * incline + k, incline=incline), BASE) for k in range(5)
    ]


def mhf_angles(trials: list[ProcessedTrial]) -> tuple[float, float]:
    """The highest walking MHF and the lowest stair MHF of the subject's steady strides."""
    walk, stairs = [], []
    for p in trials:
        ev, mode = p.events, p.trial.mode
        assert mode is not None
        mhf = ev.of_kind(EventKind.MHF)
        for idx, value in zip(ev.index[mhf], ev.value[mhf], strict=True):
            (stairs if mode[idx] == SA else walk).append(float(value))
    return max(walk), min(stairs)


@pytest.fixture(scope="module", params=[20, 25, 30], ids=lambda i: f"{i}deg-stairs")
def shallow_climber(request: pytest.FixtureRequest) -> list[ProcessedTrial]:
    return subject(int(request.param))


def test_the_defaults_miss_every_shallow_stair_ascent(
    shallow_climber: list[ProcessedTrial],
) -> None:
    for p in shallow_climber:
        acc = p.accuracy(BASE)
        assert acc.counts()[Transition.W_SA] == acc.counts()[Transition.W_SA].__class__(0, 1)
        assert not acc.false_switches


@pytest.mark.parametrize("method", ["gsa", "bo"])
def test_tuning_lifts_the_pair_on_unseen_trials_with_a_margin(
    shallow_climber: list[ProcessedTrial], method: str
) -> None:
    with threadpool_limits(1, "blas"):
        result = tune(method, Pair.STAIR_ASCENT, shallow_climber, BASE, iterations=15)
    proof = result.proof
    assert proof is not None
    assert proof.basis == "evaluation trials"  # trials 3-5: never trained on
    assert proof.offered, proof.reason
    counts = result.after.counts()
    assert counts[Transition.W_SA].correct == counts[Transition.W_SA].total == 3
    assert counts[Transition.SA_W].correct == counts[Transition.SA_W].total == 3
    assert result.after.n_false_switches == 0
    # Both thresholds between the subject's walking and stair swings, clear of both.
    walk_max, stairs_min = mhf_angles(shallow_climber)
    gap = stairs_min - walk_max
    for transition in Pair.STAIR_ASCENT.transitions:
        value = result.thresholds[transition]
        assert walk_max + 0.25 * gap <= value <= stairs_min - 0.25 * gap, (transition, value)


def test_sba_on_the_shallow_climbers_is_offered_or_says_why() -> None:
    for incline in (20, 25, 30):
        trials = subject(incline)
        try:
            result = tune("sba", Pair.STAIR_ASCENT, trials, BASE)
        except ValueError as exc:  # an estimate outside Ω or without cycles: refused in words
            refusal = str(exc)
            assert "SA" in refusal
            continue
        proof = result.proof
        assert proof is not None
        if proof.offered:
            assert result.after.counts()[Transition.W_SA].correct > 0
            assert result.after.n_false_switches <= result.before.n_false_switches
        else:
            assert proof.reason.startswith("Not offered")


def test_the_curves_are_not_the_simulator_s() -> None:
    # The stair MHFs of these subjects lie where Reznick's means put them (39.8-45.3°), and the
    # trials come at 250 Hz in newtons: another source than exotune.core.sim (100 Hz, its own
    # subject draws).
    trial = reference_trial(1, incline=20)
    assert trial.sample_rate_hz == 250.0
    walk_max, stairs_min = mhf_angles([process_trial(trial, BASE)])
    assert 36.0 < stairs_min < 42.0
    assert 24.0 < walk_max < 32.0
    assert np.max(trial.grf) > 500.0  # newtons, a 70 kg subject
