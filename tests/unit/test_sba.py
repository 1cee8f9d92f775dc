"""Statistics-based tuning (paper eq. 5): hand-computed values and every refusal."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exotune.core.events import EventKind
from exotune.core.pipeline import ProcessedTrial
from exotune.core.tuning import (
    IcfSummary,
    PopulationStats,
    TuningError,
    population_stats,
    sba_estimate,
    sba_threshold,
    tune,
)
from exotune.core.types import EXO_MODELS, TRANSITIONS, Mode, Pair, ThresholdSet, Transition
from factories import processed

BASE = ThresholdSet.default("ewalk")
W, SD = Mode.WALK.code, Mode.STAIR_DESCENT.code


def test_lower_bounded_uses_mean_plus_std() -> None:
    # W-SD: 10 · (14 + 2) / (18 + 2) = 8
    value = sba_threshold(
        10.0, IcfSummary(14.0, 2.0, 5), IcfSummary(18.0, 2.0, 50), lower_bounded=True
    )
    assert value == pytest.approx(8.0)


def test_upper_bounded_uses_mean_minus_std() -> None:
    # SD-W: 10 · (6 − 1) / (4 − 1.5) = 20
    value = sba_threshold(
        10.0, IcfSummary(6.0, 1.0, 5), IcfSummary(4.0, 1.5, 50), lower_bounded=False
    )
    assert value == pytest.approx(20.0)


def test_negative_icf_upper_bounded_keeps_the_sign() -> None:
    # S-W (θ̇ while standing up is negative): −4.32 · (−40 − 8) / (−50 − 6)
    value = sba_threshold(
        -4.32, IcfSummary(-40.0, 8.0, 5), IcfSummary(-50.0, 6.0, 50), lower_bounded=False
    )
    assert value == pytest.approx(-4.32 * 48 / 56)


@pytest.mark.parametrize(
    ("tr", "match"),
    [
        (IcfSummary(2.0, 2.0, 50), "about zero"),  # 2 − 2 = 0
        (IcfSummary(1.0, 1.0 - 1e-9, 50), "about zero"),  # relatively zero
        (IcfSummary(0.0, 0.0, 50), "about zero"),
    ],
)
def test_denominator_near_zero_is_refused(tr: IcfSummary, match: str) -> None:
    with pytest.raises(TuningError, match=match):
        sba_threshold(9.0, IcfSummary(5.0, 1.0, 5), tr, lower_bounded=False, label="SD-W")


def test_sign_flip_is_refused() -> None:
    # Subject: 1 − 2 = −1, population: 4 − 1.5 = 2.5 → the threshold would turn negative.
    with pytest.raises(TuningError, match="opposite signs"):
        sba_threshold(9.0, IcfSummary(1.0, 2.0, 5), IcfSummary(4.0, 1.5, 50), lower_bounded=False)


def test_non_finite_statistics_are_refused() -> None:
    with pytest.raises(TuningError, match="not all finite"):
        sba_threshold(
            9.0, IcfSummary(5.0, math.nan, 1), IcfSummary(4.0, 1.5, 50), lower_bounded=False
        )


def descent_trial(go_values: list[float], back_values: list[float]) -> ProcessedTrial:
    """Walk/descent alternating every 2 s with one HS per second, 10 ms after each label change."""
    n_cycles = len(go_values)
    labels: list[int] = []
    for _ in range(n_cycles):
        labels += [W] * 200 + [SD] * 200
    labels += [W] * 200
    index, value = [], []
    for k in range(n_cycles):
        start = 400 * k
        index += [start + 100, start + 210, start + 300, start + 410]
        value += [3.0, go_values[k], 15.0, back_values[k]]
    return processed(labels, index, EventKind.HS, value, name="descent.csv")


POPULATION = PopulationStats(
    "ewalk",
    {
        Transition.W_SD: IcfSummary(15.0, 1.0, 100),  # + → 16
        Transition.SD_W: IcfSummary(3.0, 1.0, 100),  # − → 2
    },
    "hand-made for this test",
)


def test_estimate_from_a_subjects_transition_cycles() -> None:
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[1.0, 2.0])
    estimate = sba_estimate([trial], Pair.STAIR_DESCENT, POPULATION)
    new_go = 8.0 + np.std([7.0, 9.0], ddof=1)
    new_back = 1.5 - np.std([1.0, 2.0], ddof=1)
    assert estimate.values[0] == pytest.approx(BASE[Transition.W_SD] * new_go / 16.0)
    assert estimate.values[1] == pytest.approx(BASE[Transition.SD_W] * new_back / 2.0)
    assert estimate.subject[Transition.W_SD].n == 2


def test_fewer_than_two_cycles_is_refused() -> None:
    trial = descent_trial(go_values=[7.0], back_values=[1.0])
    with pytest.raises(TuningError, match="1 detected transition cycle"):
        sba_estimate([trial], Pair.STAIR_DESCENT, POPULATION)


def test_result_outside_the_search_space_is_refused_not_clipped() -> None:
    # SD-W: 9.62 · (8 − 0.7) / 2 ≈ 35 > 25.
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[7.5, 8.5])
    with pytest.raises(TuningError, match=r"outside the search space \[0, 25\]"):
        sba_estimate([trial], Pair.STAIR_DESCENT, POPULATION)


def test_missing_population_transition_is_refused() -> None:
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[1.0, 2.0])
    partial = PopulationStats("ewalk", {Transition.W_SD: IcfSummary(15.0, 1.0, 100)})
    with pytest.raises(TuningError, match="SD-W: no population ICF statistics"):
        sba_estimate([trial], Pair.STAIR_DESCENT, partial)


def test_tune_sba_changes_only_the_pair_and_evaluates_nothing() -> None:
    trials = [descent_trial([7.0, 9.0], [1.0, 2.0]), descent_trial([8.0, 8.5], [1.5, 1.0])]
    result = tune("sba", Pair.STAIR_DESCENT, trials, BASE, population=POPULATION)
    assert result.evaluations == 0
    assert result.trace == []
    assert result.thresholds.values[:4] == BASE.values[:4]
    assert result.pair_values != (BASE[Transition.W_SD], BASE[Transition.SD_W])
    assert math.isfinite(result.best_j)
    assert result.to_dict()["method"] == "sba"


@pytest.mark.parametrize("exo", EXO_MODELS)
def test_packaged_population_statistics_say_where_they_come_from(exo: str) -> None:
    stats = population_stats(exo)
    assert stats.exo_model == exo
    assert "SIMULATED" in stats.provenance
    assert set(stats.stats) == set(TRANSITIONS)
    for s in stats.stats.values():
        assert s.n >= 2
        assert math.isfinite(s.mean)
        assert s.std > 0
    assert PopulationStats.from_dict(stats.to_dict()) == stats


def test_unknown_exoskeleton_has_no_statistics() -> None:
    with pytest.raises(TuningError, match="no population ICF statistics"):
        population_stats("mystery-exo")
    with pytest.raises(ValueError, match="malformed"):
        PopulationStats.from_dict({"exo_model": "x", "stats": {"W-S": {"mean": 1}}})
