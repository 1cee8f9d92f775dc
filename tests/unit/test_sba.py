"""Statistics-based tuning (paper eq. 5): hand-computed values and every refusal."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from exotune.core.events import EventKind
from exotune.core.pipeline import ProcessedTrial, evaluate, process_trial
from exotune.core.sim import draw_subject, simulate_subject
from exotune.core.tuning import (
    IcfSummary,
    PairNotTunable,
    PopulationStats,
    TuningError,
    population_stats,
    sba_estimate,
    sba_threshold,
    split_trials,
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


def descent_trial(
    go_values: list[float],
    back_values: list[float],
    *,
    back_delay: int = 10,
    steady: float = 15.0,
) -> ProcessedTrial:
    """Walk/descent alternating every 2 s with one HS per second, 10 ms after each label change.

    The HS of each descent → walk cycle comes ``back_delay`` samples after its label; the
    second descent HS has ICF-2 ``steady``.
    """
    n_cycles = len(go_values)
    labels: list[int] = []
    for _ in range(n_cycles):
        labels += [W] * 200 + [SD] * 200
    labels += [W] * 200
    index, value = [], []
    for k in range(n_cycles):
        start = 400 * k
        index += [start + 100, start + 210, start + 300, start + 400 + back_delay]
        value += [3.0, go_values[k], steady, back_values[k]]
    return processed(labels, index, EventKind.HS, value, name="descent.csv")


#: A population whose trained thresholds differ from Table I, so a test sees which one is used.
TH_TR = {Transition.W_SD: 12.0, Transition.SD_W: 6.0}
POPULATION = PopulationStats(
    "ewalk",
    {
        Transition.W_SD: IcfSummary(15.0, 1.0, 100),  # + → 16
        Transition.SD_W: IcfSummary(3.0, 1.0, 100),  # − → 2
    },
    "hand-made for this test",
    thresholds=TH_TR,
)


def test_estimate_scales_the_populations_trained_threshold_by_eq_5() -> None:
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[1.0, 2.0])
    estimate = sba_estimate([trial], Pair.STAIR_DESCENT, POPULATION)
    new_go = 8.0 + np.std([7.0, 9.0], ddof=1)
    new_back = 1.5 - np.std([1.0, 2.0], ddof=1)
    assert estimate.formula is not None  # eq. 5's own values, before the margin step
    assert estimate.formula[0] == pytest.approx(12.0 * new_go / 16.0)
    assert estimate.formula[1] == pytest.approx(6.0 * new_back / 2.0)
    assert estimate.subject[Transition.W_SD].n == 2
    assert len(estimate.notes) == 2  # one margin check per threshold (test_sba_margin.py)


def test_a_subject_the_defaults_miss_still_gets_an_estimate() -> None:
    # ICF-2 of 7 and 9 at the descent cycles (9.5 at the next step): below W-SD = 10.37,
    # so the defaults detect none.
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[1.0, 2.0], steady=9.5)
    assert trial.accuracy(BASE).counts()[Transition.W_SD].correct == 0
    estimate = sba_estimate([trial], Pair.STAIR_DESCENT, POPULATION)
    assert all(0.0 <= v <= 25.0 for v in estimate.values)
    go, back = Pair.STAIR_DESCENT.transitions
    tuned = BASE.with_values({go: estimate.values[0], back: estimate.values[1]})
    assert trial.accuracy(tuned).counts()[Transition.W_SD].correct > 0


def test_a_cycle_later_than_one_gait_cycle_still_counts() -> None:
    # The walking HS comes 1.5 s after the SD-W label (a gait cycle here is 1.0 s), but
    # before the next label: it is that transition's cycle.
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[1.0, 2.0], back_delay=150)
    # eq. 5 alone: the late heel strike also ends the next W-SD cycle, which leaves the
    # margin step no gap for W-SD (test_sba_margin.py); the cycles are what this test checks.
    estimate = sba_estimate([trial], Pair.STAIR_DESCENT, POPULATION, margin=False)
    assert estimate.subject[Transition.SD_W].n == 2
    assert estimate.values[1] == pytest.approx(6.0 * (1.5 - np.std([1.0, 2.0], ddof=1)) / 2.0)


def test_fewer_than_two_labelled_transitions_is_refused_naming_them() -> None:
    trial = descent_trial(go_values=[7.0], back_values=[1.0])
    with pytest.raises(PairNotTunable, match="hold 1 labelled W-SD transition"):
        sba_estimate([trial], Pair.STAIR_DESCENT, POPULATION)


def test_a_labelled_transition_without_its_event_is_named() -> None:
    # Two labelled SD-W transitions; the second has no heel strike before the trial ends.
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[1.0, 2.0])
    keep = trial.events.index != 810
    events = replace(
        trial.events,
        **{f: getattr(trial.events, f)[keep] for f in ("index", "time_s", "kind", "value")},
        angle_deg=trial.events.angle_deg[keep],
    )
    cut = ProcessedTrial(trial.trial, events)
    with pytest.raises(PairNotTunable) as caught:
        sba_estimate([cut], Pair.STAIR_DESCENT, POPULATION)
    message = str(caught.value)
    assert "of 2 labelled SD-W transitions, 1 have no heel-strike event" in message
    assert "descent.csv at 8.00 s" in message
    assert "only 1 transition cycle(s) remain" in message


def test_result_outside_the_search_space_is_refused_not_clipped() -> None:
    # SD-W: 6 · (8 − 0.7) / 2 ≈ 21.9 < 25, so push it: 6 · (9.5 − 0.7) / 2 ≈ 26.4 > 25.
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[9.0, 10.0])
    with pytest.raises(PairNotTunable, match=r"outside the search space \[0, 25\]"):
        sba_estimate([trial], Pair.STAIR_DESCENT, POPULATION)


def test_missing_population_transition_is_refused() -> None:
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[1.0, 2.0])
    partial = PopulationStats(
        "ewalk", {Transition.W_SD: IcfSummary(15.0, 1.0, 100)}, thresholds=TH_TR
    )
    with pytest.raises(TuningError, match="SD-W: no population ICF statistics"):
        sba_estimate([trial], Pair.STAIR_DESCENT, partial)


def test_statistics_without_their_own_thresholds_are_refused() -> None:
    """Eq. 5 divides by ICF_tr; a TH_tr of another population (Table I) must not be used."""
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[1.0, 2.0])
    no_th_tr = replace(POPULATION, thresholds=None)
    with pytest.raises(PairNotTunable, match="no threshold TH_tr trained on the same population"):
        sba_estimate([trial], Pair.STAIR_DESCENT, no_th_tr)


def test_a_table_i_th_tr_of_an_untrained_transition_is_said_in_the_notes() -> None:
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[1.0, 2.0])
    untrained = replace(POPULATION, untrained={Transition.SD_W: "SD-W: no negatives"})
    estimate = sba_estimate([trial], Pair.STAIR_DESCENT, untrained)
    note, *margin_notes = estimate.notes
    assert len(margin_notes) == 2
    assert note.startswith("SD-W: TH_tr = 6 is the Table I default")
    assert "(SD-W: no negatives)" in note
    other = descent_trial(go_values=[8.0, 8.5], back_values=[1.5, 1.0])
    result = tune("sba", Pair.STAIR_DESCENT, [trial, other], BASE, population=untrained)
    assert note in result.notes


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
    assert stats.data == "simulated"
    assert "SIMULATED" in stats.provenance
    assert set(stats.stats) == set(TRANSITIONS)
    for s in stats.stats.values():
        assert s.n >= 2
        assert math.isfinite(s.mean)
        assert s.std > 0
    assert PopulationStats.from_dict(stats.to_dict()) == stats


@pytest.mark.parametrize("exo", EXO_MODELS)
def test_packaged_th_tr_is_trained_on_the_population_of_its_statistics(exo: str) -> None:
    """TH_tr is the trained threshold, Table I only where training had no data (ICF-3)."""
    stats = population_stats(exo)
    table_i = ThresholdSet.default(exo)
    assert stats.thresholds is not None
    assert set(stats.thresholds) == set(TRANSITIONS)
    assert set(stats.untrained) == {Transition.W_S, Transition.S_W}  # no steady THR events
    for t in TRANSITIONS:
        low, high = t.pair.bounds_deg
        assert low <= stats.thresholds[t] <= high
        if t in stats.untrained:
            assert stats.thresholds[t] == table_i[t]
        else:  # trained: it separates the population's transition cycles from steady state
            assert stats.thresholds[t] != table_i[t]
            mean = stats.stats[t].mean
            assert (mean > stats.thresholds[t]) is t.lower_bounded


def test_unknown_exoskeleton_has_no_statistics() -> None:
    with pytest.raises(TuningError, match="no population ICF statistics"):
        population_stats("mystery-exo")
    with pytest.raises(ValueError, match="malformed"):
        PopulationStats.from_dict({"exo_model": "x", "stats": {"W-S": {"mean": 1}}})


@pytest.mark.parametrize(("exo", "seed"), [("ewalk", 0), ("ewalk", 1), ("autonomyo", 2)])
def test_a_simulated_outlier_the_defaults_miss_gets_an_estimate_in_omega(
    exo: str, seed: int
) -> None:
    """Low stair flexion (ascent MHF 40-46° < W-SA): SBA from the packaged statistics."""
    rng = np.random.default_rng(seed)
    subject = draw_subject(
        rng, code="SIM-X", exo_model=exo, profile="outlier", outlier_kind="low_stair_flexion"
    )
    base = ThresholdSet.default(exo)
    trials = [process_trial(s.trial, base) for s in simulate_subject(subject, rng)]
    train, _, _ = split_trials(trials, Pair.STAIR_ASCENT)
    assert evaluate(train, base).counts()[Transition.W_SA].correct == 0
    estimate = sba_estimate(train, Pair.STAIR_ASCENT, population_stats(exo))
    low, high = Pair.STAIR_ASCENT.bounds_deg
    assert all(low <= v <= high for v in estimate.values)
    w_sa = estimate.values[0]
    assert w_sa < estimate.subject[Transition.W_SA].mean  # its stair cycles now pass W-SA
    tuned = base.with_values({Transition.W_SA: w_sa})
    assert evaluate(train, tuned).counts()[Transition.W_SA].correct > 0
