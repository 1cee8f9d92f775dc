"""Issue 3 acceptance on a small real cohort: 4 simulated eWalk outliers, one per kind.

The full run is ``benchmarks/reproduce.py`` → ``docs/reproduction.md``; with seed 0 these
are the first four subjects of its eWalk outlier cohort. Each subject's affected pair is
tuned from the paper's Table I thresholds with BO (30 iterations, seed 0) and with GSA,
training on trials 1-2 and evaluating on trials 3-5 (the default split).
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass

import pytest
from threadpoolctl import threadpool_limits

from exotune.core.accuracy import AccuracyReport, lost_detections
from exotune.core.pipeline import process_trial
from exotune.core.sim import OUTLIER_KINDS, simulate_cohort
from exotune.core.tuning import TuningResult, tune
from exotune.core.types import Pair, ThresholdSet

SEED = 0
BASE = ThresholdSet.default("ewalk")
#: The pair each outlier kind gets wrong with the default thresholds (docs/accuracy.md).
AFFECTED = {
    "low_stair_flexion": Pair.STAIR_ASCENT,
    "small_step_descent": Pair.STAIR_DESCENT,
    "slow_sit": Pair.SIT,
    "misaligned": Pair.STAIR_ASCENT,
}


@dataclass(frozen=True)
class Outcome:
    code: str
    kind: str
    pair: Pair
    bo: TuningResult
    gsa: TuningResult


def pair_accuracy(report: AccuracyReport, pair: Pair) -> float:
    counts = report.counts()
    a, b = (counts[t] for t in pair.transitions)
    return 100.0 * (a.correct + b.correct) / (a.total + b.total)


@pytest.fixture(scope="module")
def outcomes() -> dict[str, Outcome]:
    out: dict[str, Outcome] = {}
    with threadpool_limits(limits=1, user_api="blas"):  # the GP is tiny; threads only hurt
        for params, sims in simulate_cohort(4, seed=SEED, exo_model="ewalk", profile="outlier"):
            assert params.outlier_kind is not None
            trials = [process_trial(s.trial, BASE) for s in sims]
            pair = AFFECTED[params.outlier_kind]
            bo = tune("bo", pair, trials, BASE, iterations=30, seed=0)
            gsa = tune("gsa", pair, trials, BASE)
            out[params.outlier_kind] = Outcome(params.code, params.outlier_kind, pair, bo, gsa)
    return out


def test_one_subject_per_kind_with_its_pair_missed(outcomes: dict[str, Outcome]) -> None:
    assert set(outcomes) == set(OUTLIER_KINDS)
    for o in outcomes.values():
        assert len(o.bo.before.trials) == 3  # evaluation trials 3-5
        if o.kind == "misaligned":
            # Its stair swings pass through the THR band (a false sit each); judged at its
            # heel strike, the swing's MHF now meets a FSM back in walk and W-SA fires
            # (docs/architecture.md 2.2): the pair is no longer missed outright, nor whole.
            assert 0.0 < pair_accuracy(o.bo.before, o.pair) < 100.0, o.kind
        else:
            assert pair_accuracy(o.bo.before, o.pair) == 0.0, o.kind
        assert o.bo.evaluations == 30


def test_bo_raises_the_affected_pair_by_20_points_on_average(
    outcomes: dict[str, Outcome],
) -> None:
    gains = [
        pair_accuracy(o.bo.after, o.pair) - pair_accuracy(o.bo.before, o.pair)
        for o in outcomes.values()
    ]
    assert statistics.fmean(gains) >= 20.0, gains


@pytest.mark.parametrize(
    "kind", ["low_stair_flexion", "small_step_descent", "slow_sit", "misaligned"]
)
def test_bo_loses_at_most_one_detection(outcomes: dict[str, Outcome], kind: str) -> None:
    o = outcomes[kind]
    assert lost_detections(o.bo.before, o.bo.after) <= 1


@pytest.mark.parametrize("kind", OUTLIER_KINDS)
def test_the_grid_minimum_loses_at_most_one_detection(
    outcomes: dict[str, Outcome], kind: str
) -> None:
    o = outcomes[kind]
    assert lost_detections(o.gsa.before, o.gsa.after) <= 1


def test_bo_best_j_within_5_percent_of_the_grid_minimum_for_3_of_4(
    outcomes: dict[str, Outcome],
) -> None:
    ratios = {k: o.bo.best_j / o.gsa.best_j for k, o in outcomes.items()}
    assert all(o.gsa.best_j > 0 for o in outcomes.values())
    assert sum(r <= 1.05 for r in ratios.values()) >= 3, ratios
