"""ML-trained thresholds: linear boundaries, the comparison table, population training."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exotune.core.training import (
    CLASSIFIERS,
    IcfSamples,
    IcfStats,
    TrainingError,
    compare_classifiers,
    train_population,
    train_threshold,
)
from exotune.core.types import TRANSITIONS, ThresholdSet, Transition


def separable(transition: Transition, *, seed: int = 0, n: int = 60) -> IcfSamples:
    """Positives in [50, 56], negatives in [30, 40], swapped for upper-bounded transitions."""
    rng = np.random.default_rng(seed)
    high = rng.uniform(50.0, 56.0, n)
    low = rng.uniform(30.0, 40.0, n)
    if transition.lower_bounded:
        return IcfSamples(positives=high, negatives=low)
    return IcfSamples(positives=low, negatives=high)


def gap(samples: IcfSamples) -> tuple[float, float]:
    """The open interval between the two classes."""
    pos, neg = samples.positives, samples.negatives
    if pos.min() > neg.max():
        return float(neg.max()), float(pos.min())
    return float(pos.max()), float(neg.min())


# --- IcfSamples / IcfStats ---------------------------------------------------------------


def test_samples_are_read_only_float_copies() -> None:
    raw = [1, 2, 3]
    samples = IcfSamples(positives=raw, negatives=np.array([4.0]))  # type: ignore[arg-type]
    assert samples.positives.dtype == np.float64
    with pytest.raises(ValueError, match="read-only"):
        samples.positives[0] = 9.0


def test_samples_must_be_one_dimensional() -> None:
    with pytest.raises(ValueError, match="1-D"):
        IcfSamples(positives=np.ones((2, 2)), negatives=np.ones(3))


def test_stats_use_sample_std() -> None:
    stats = IcfStats.of([1.0, 2.0, 3.0, 4.0])
    assert stats.n == 4
    assert stats.mean == pytest.approx(2.5)
    assert stats.std == pytest.approx(math.sqrt(5.0 / 3.0))


def test_stats_of_one_and_no_values_are_nan() -> None:
    one = IcfStats.of([7.0])
    assert (one.mean, one.n) == (7.0, 1)
    assert math.isnan(one.std)
    none = IcfStats.of([])
    assert none.n == 0
    assert math.isnan(none.mean)
    assert math.isnan(none.std)
    assert none.to_dict() == {"mean": None, "std": None, "n": 0}


# --- train_threshold -----------------------------------------------------------------------


@pytest.mark.parametrize("method", ["lr", "svm"])
@pytest.mark.parametrize("transition", [Transition.W_SA, Transition.SA_W])
def test_linear_threshold_lies_strictly_between_classes(
    method: str, transition: Transition
) -> None:
    samples = separable(transition)
    low, high = gap(samples)
    threshold = train_threshold(samples, transition, method=method)  # type: ignore[arg-type]
    assert low < threshold < high


def test_threshold_in_velocity_units_for_sit() -> None:
    # ICF-3 (deg/s): flexing fast through THR before sitting, slowly while walking.
    rng = np.random.default_rng(4)
    samples = IcfSamples(rng.normal(60.0, 5.0, 40), rng.normal(-10.0, 5.0, 80))
    threshold = train_threshold(samples, Transition.W_S)
    assert gap(samples)[0] < threshold < gap(samples)[1]


@pytest.mark.parametrize("method", ["lr", "svm"])
@pytest.mark.parametrize("transition", [Transition.W_SD, Transition.SD_W])
def test_wrong_direction_raises(method: str, transition: Transition) -> None:
    right = separable(transition)
    wrong = IcfSamples(positives=right.negatives, negatives=right.positives)
    with pytest.raises(TrainingError, match="expected direction"):
        train_threshold(wrong, transition, method=method)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("positives", "negatives", "missing"),
    [([], [1.0, 2.0], "no positives"), ([5.0, 6.0], [], "no negatives")],
)
def test_missing_class_raises_and_names_it(
    positives: list[float], negatives: list[float], missing: str
) -> None:
    samples = IcfSamples(np.array(positives), np.array(negatives))
    with pytest.raises(TrainingError, match=f"W-SA: {missing}"):
        train_threshold(samples, Transition.W_SA)


def test_non_finite_values_raise() -> None:
    samples = IcfSamples(np.array([50.0, math.nan]), np.array([30.0, 31.0]))
    with pytest.raises(TrainingError, match="not finite"):
        train_threshold(samples, Transition.W_SA)


def test_constant_feature_raises() -> None:
    samples = IcfSamples(np.full(5, 40.0), np.full(5, 40.0))
    with pytest.raises(TrainingError, match="same value"):
        train_threshold(samples, Transition.W_SA)


def test_unknown_method_is_refused() -> None:
    with pytest.raises(ValueError, match="'lr' or 'svm'"):
        train_threshold(separable(Transition.W_SA), Transition.W_SA, method="knn")  # type: ignore[arg-type]


def test_threshold_is_deterministic() -> None:
    samples = separable(Transition.W_SA, seed=3)
    for method in ("lr", "svm"):
        first = train_threshold(samples, Transition.W_SA, method=method, seed=7)  # type: ignore[arg-type]
        second = train_threshold(samples, Transition.W_SA, method=method, seed=7)  # type: ignore[arg-type]
        assert first == second


@settings(max_examples=40, deadline=None)
@given(
    negative_mean=st.floats(-50.0, 50.0),
    spread=st.floats(0.5, 5.0),
    separation=st.floats(8.0, 20.0),
    n_positive=st.integers(10, 80),
    n_negative=st.integers(10, 80),
    seed=st.integers(0, 2**32 - 1),
)
def test_lr_threshold_lies_between_class_means(
    negative_mean: float,
    spread: float,
    separation: float,
    n_positive: int,
    n_negative: int,
    seed: int,
) -> None:
    rng = np.random.default_rng(seed)
    positive_mean = negative_mean + separation * spread
    samples = IcfSamples(
        rng.normal(positive_mean, spread, n_positive), rng.normal(negative_mean, spread, n_negative)
    )
    threshold = train_threshold(samples, Transition.W_SA)
    assert np.mean(samples.negatives) < threshold < np.mean(samples.positives)


# --- compare_classifiers -------------------------------------------------------------------


@pytest.mark.parametrize("transition", [Transition.W_SA, Transition.SA_W])
def test_comparison_on_separable_data(transition: Transition) -> None:
    samples = separable(transition)
    low, high = gap(samples)
    results = compare_classifiers(samples, transition)
    assert [r.classifier for r in results] == list(CLASSIFIERS)
    assert CLASSIFIERS == ("LR", "SVM", "KNN", "NB", "RF", "GB")
    for r in results:
        assert r.transition is transition
        assert r.stratified, r.note
        assert (r.n_train, r.n_test) == (108, 12)
        assert r.accuracy_pct == 100.0, r.classifier
        assert low < r.threshold < high, (r.classifier, r.threshold, r.note)
        assert r.note == ""


def test_comparison_is_deterministic_with_seed() -> None:
    rng = np.random.default_rng(11)
    samples = IcfSamples(rng.normal(12.0, 3.0, 50), rng.normal(4.0, 3.0, 150))  # overlapping
    first = compare_classifiers(samples, Transition.W_SD, seed=5)
    second = compare_classifiers(samples, Transition.W_SD, seed=5)
    assert [r.to_dict() for r in first] == [r.to_dict() for r in second]


def test_comparison_falls_back_without_enough_samples() -> None:
    samples = IcfSamples(np.array([50.0]), np.array([30.0, 31.0, 32.0]))
    results = compare_classifiers(samples, Transition.W_SA)
    assert len(results) == len(CLASSIFIERS)
    for r in results:
        assert not r.stratified
        assert (r.n_train, r.n_test) == (4, 4)
        assert "too few samples for a stratified" in r.note
    knn = next(r for r in results if r.classifier == "KNN")
    assert "k reduced to 4" in knn.note


def test_comparison_reports_no_single_threshold() -> None:
    # Positives in the middle, negatives on both sides: KNN flips twice along the axis.
    rng = np.random.default_rng(2)
    samples = IcfSamples(
        rng.uniform(45.0, 50.0, 60),
        np.concatenate([rng.uniform(30.0, 35.0, 60), rng.uniform(60.0, 65.0, 60)]),
    )
    knn = next(r for r in compare_classifiers(samples, Transition.W_SA) if r.classifier == "KNN")
    assert math.isnan(knn.threshold)
    assert "not a single threshold" in knn.note
    assert knn.to_dict()["threshold"] is None


def test_comparison_flags_wrong_direction() -> None:
    right = separable(Transition.W_SA)
    wrong = IcfSamples(positives=right.negatives, negatives=right.positives)
    for r in compare_classifiers(wrong, Transition.W_SA):
        assert math.isnan(r.threshold), r.classifier
        assert "direction" in r.note


def test_comparison_refuses_missing_class() -> None:
    with pytest.raises(TrainingError, match="no negatives"):
        compare_classifiers(IcfSamples(np.array([1.0, 2.0]), np.array([])), Transition.S_W)


def test_comparison_checks_test_fraction() -> None:
    with pytest.raises(ValueError, match="test_fraction"):
        compare_classifiers(separable(Transition.W_SA), Transition.W_SA, test_fraction=1.0)


# --- train_population ----------------------------------------------------------------------


def test_population_training_trains_and_reports_everything() -> None:
    samples = {t: separable(t, seed=i) for i, t in enumerate(TRANSITIONS) if t.pair.name != "SIT"}
    samples[Transition.W_S] = IcfSamples(np.array([]), np.array([-10.0, -5.0, 0.0]))
    result = train_population(samples, exo_model="ewalk")  # S-W is not given at all

    assert set(result.trained) == {
        Transition.W_SA,
        Transition.SA_W,
        Transition.W_SD,
        Transition.SD_W,
    }
    assert set(result.untrained) == {Transition.W_S, Transition.S_W}
    assert "no positives" in result.untrained[Transition.W_S]
    assert "no samples given" in result.untrained[Transition.S_W]
    default = ThresholdSet.default("ewalk")
    assert result.thresholds[Transition.W_S] == default[Transition.W_S]
    assert result.thresholds[Transition.S_W] == default[Transition.S_W]
    for t, value in result.trained.items():
        assert result.thresholds[t] == value
        low, high = gap(samples[t])
        assert low < value < high
        assert [r.classifier for r in result.comparison[t]] == list(CLASSIFIERS)
        assert result.sample_counts[t] == (60, 60)
        assert result.positive_stats[t] == IcfStats.of(samples[t].positives)
        assert result.negative_stats[t] == IcfStats.of(samples[t].negatives)
    assert result.sample_counts[Transition.W_S] == (0, 3)
    assert result.sample_counts[Transition.S_W] == (0, 0)
    assert Transition.W_S not in result.comparison

    # The stair-descent thresholds (between 40 and 50) lie outside Ω = [0, 25]: kept, reported.
    assert result.thresholds[Transition.W_SD] == result.trained[Transition.W_SD]
    assert any(w.startswith("trained threshold W-SD") for w in result.warnings)
    assert any(w.startswith("trained threshold SD-W") for w in result.warnings)
    assert not any("W-SA" in w for w in result.warnings)


def test_population_training_lists_wrong_direction_as_untrained() -> None:
    right = separable(Transition.W_SA)
    wrong = IcfSamples(positives=right.negatives, negatives=right.positives)
    result = train_population({Transition.W_SA: wrong}, exo_model="autonomyo", method="svm")
    assert "expected direction" in result.untrained[Transition.W_SA]
    assert result.thresholds == ThresholdSet.default("autonomyo")
    assert Transition.W_SA in result.comparison  # still tabulated, with notes


def test_population_to_dict_is_plain_json() -> None:
    samples = {"W-SA": separable(Transition.W_SA), "SA-W": separable(Transition.SA_W)}
    result = train_population(samples, exo_model="ewalk", seed=3)  # type: ignore[arg-type]
    doc = result.to_dict()
    text = json.dumps(doc, allow_nan=False)
    back = json.loads(text)
    assert back["exo_model"] == "ewalk"
    assert set(back["trained"]) == {"W-SA", "SA-W"}
    assert set(back["untrained"]) == {"W-S", "S-W", "W-SD", "SD-W"}
    assert back["positive_stats"]["W-S"] == {"mean": None, "std": None, "n": 0}
    assert back["sample_counts"]["W-SA"] == {"positives": 60, "negatives": 60}
    assert len(back["comparison"]["SA-W"]) == 6
    assert ThresholdSet.from_dict(back["thresholds"]) == result.thresholds


def test_population_training_is_deterministic() -> None:
    samples = {t: separable(t, seed=1) for t in (Transition.W_SA, Transition.SA_W)}
    first = train_population(samples, exo_model="ewalk", seed=9).to_dict()
    second = train_population(samples, exo_model="ewalk", seed=9).to_dict()
    assert first == second


def test_population_training_without_comparison() -> None:
    result = train_population(
        {Transition.W_SA: separable(Transition.W_SA)}, exo_model="ewalk", compare=False
    )
    assert result.comparison == {}
    assert Transition.W_SA in result.trained
