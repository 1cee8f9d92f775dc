"""Default thresholds on simulated cohorts: typical subjects ≥ 90 %, outliers' pair clearly worse.

The same cohorts are tabulated in docs/accuracy.md by benchmarks/cohort_accuracy.py.
"""

from __future__ import annotations

from functools import cache

import pytest

from exotune.core.accuracy import AccuracyReport
from exotune.core.pipeline import evaluate
from exotune.core.sim import simulate_cohort
from exotune.core.types import Pair, ThresholdSet

AFFECTED = {
    "low_stair_flexion": Pair.STAIR_ASCENT,
    "small_step_descent": Pair.STAIR_DESCENT,
    "slow_sit": Pair.SIT,
    "misaligned": Pair.STAIR_ASCENT,
}


@cache
def cohort(exo: str, profile: str) -> dict[str, AccuracyReport]:
    th = ThresholdSet.default(exo)
    by_kind: dict[str, list] = {}
    for _, sims in simulate_cohort(10, seed=0, exo_model=exo, profile=profile):
        kind = sims[0].trial.metadata.get("outlier_kind", "typical")
        by_kind.setdefault(kind, []).extend(evaluate([s.trial for s in sims], th).trials)
    return {k: AccuracyReport(tuple(v)) for k, v in by_kind.items()}


def pair_accuracy(report: AccuracyReport, pair: Pair) -> float:
    counts = report.counts()
    a, b = (counts[t] for t in pair.transitions)
    return 100.0 * (a.correct + b.correct) / (a.total + b.total)


@pytest.mark.parametrize("exo", ["ewalk", "autonomyo"])
def test_typical_cohort_is_recognised_with_default_thresholds(exo: str) -> None:
    report = cohort(exo, "typical")["typical"]
    assert len(report.trials) == 50
    assert report.overall().total == 300
    assert report.overall().accuracy >= 90.0
    for counts in report.counts().values():
        assert counts.accuracy >= 80.0


@pytest.mark.parametrize("exo", ["ewalk", "autonomyo"])
def test_each_outlier_kind_loses_its_pair(exo: str) -> None:
    typical = cohort(exo, "typical")["typical"]
    outliers = cohort(exo, "outlier")
    assert set(outliers) == set(AFFECTED)
    for kind, report in outliers.items():
        pair = AFFECTED[kind]
        assert pair_accuracy(report, pair) <= pair_accuracy(typical, pair) - 40.0, kind
