"""The population threshold set: train every transition and collect the ICF statistics."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..types import TRANSITIONS, ThresholdSet, Transition
from .compare import ClassifierResult, compare_classifiers
from .samples import IcfSamples, IcfStats, TrainingError, _json_float
from .threshold import _METHOD_NAMES, Method, train_threshold


@dataclass(frozen=True, eq=False)
class PopulationTraining:
    """Result of ``train_population``.

    Attributes
    ----------
    thresholds
        ``ThresholdSet.default(exo_model)`` with the trained thresholds in place; the
        transitions in ``untrained`` keep their default.
    method
        ``"lr"`` or ``"svm"``.
    seed
        Seed of the classifiers and of the comparison's split.
    trained
        The trained thresholds (deg or deg/s) by transition.
    untrained
        Transitions that kept their default threshold, with the reason.
    positive_stats
        ICF statistics at the transition cycles (positives): the "training population
        ICF statistics" that statistics-based tuning (paper eq. 5) scales by.
    negative_stats
        ICF statistics at the steady-state events (negatives).
    sample_counts
        ``(n_positives, n_negatives)`` by transition (``(0, 0)`` when none were given).
    comparison
        The classifier comparison table by transition (absent when it could not be run).
    warnings
        Trained thresholds that lie outside their search space Ω (kept, not clipped) and
        comparisons that failed; the caller decides what to do.
    """

    thresholds: ThresholdSet
    method: str
    seed: int
    trained: dict[Transition, float]
    untrained: dict[Transition, str]
    positive_stats: dict[Transition, IcfStats]
    negative_stats: dict[Transition, IcfStats]
    sample_counts: dict[Transition, tuple[int, int]]
    comparison: dict[Transition, list[ClassifierResult]] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-ready dict: transition names as keys, plain floats, nan as None."""
        return {
            "exo_model": self.thresholds.exo_model,
            "method": self.method,
            "seed": self.seed,
            "thresholds": self.thresholds.to_dict(),
            "trained": {t.value: _json_float(v) for t, v in self.trained.items()},
            "untrained": {t.value: reason for t, reason in self.untrained.items()},
            "positive_stats": {t.value: s.to_dict() for t, s in self.positive_stats.items()},
            "negative_stats": {t.value: s.to_dict() for t, s in self.negative_stats.items()},
            "sample_counts": {
                t.value: {"positives": p, "negatives": n}
                for t, (p, n) in self.sample_counts.items()
            },
            "comparison": {
                t.value: [r.to_dict() for r in rows] for t, rows in self.comparison.items()
            },
            "warnings": list(self.warnings),
        }


def train_population(
    samples_by_transition: Mapping[Transition, IcfSamples],
    *,
    exo_model: str,
    method: Method = "lr",
    seed: int = 0,
    compare: bool = True,
) -> PopulationTraining:
    """Train the population threshold set and the ICF statistics SBA needs.

    Parameters
    ----------
    samples_by_transition
        ICF samples by transition (keys may be ``Transition`` or its name, e.g. ``"W-SA"``).
        Transitions that are absent keep their default threshold.
    exo_model
        ``"ewalk"`` or ``"autonomyo"``: whose Table I defaults and THR band to start from.
    method
        Classifier that sets the thresholds, ``"lr"`` or ``"svm"``.
    seed
        Seed of the classifiers and of the comparison split.
    compare
        Also build the six-family comparison table per transition.

    Returns
    -------
    PopulationTraining
        Thresholds, per-transition statistics and counts, comparison, untrained
        transitions with reasons, and warnings.

    Notes
    -----
    Nothing is dropped silently: a transition that cannot be trained (no samples, a
    missing class, non-finite values, wrong-direction data) keeps the Table I default
    and is listed in ``untrained`` with the reason. Trained thresholds outside Ω are
    kept and reported in ``warnings``, never clipped.
    """
    if method not in _METHOD_NAMES:
        raise ValueError(f"method must be 'lr' or 'svm', got {method!r}")
    given = {Transition(k): v for k, v in samples_by_transition.items()}
    defaults = ThresholdSet.default(exo_model)
    trained: dict[Transition, float] = {}
    untrained: dict[Transition, str] = {}
    positive_stats: dict[Transition, IcfStats] = {}
    negative_stats: dict[Transition, IcfStats] = {}
    counts: dict[Transition, tuple[int, int]] = {}
    comparison: dict[Transition, list[ClassifierResult]] = {}
    warnings: list[str] = []
    for transition in TRANSITIONS:
        samples = given.get(transition)
        if samples is None:
            samples = IcfSamples(np.empty(0), np.empty(0))
            untrained[transition] = f"{transition.value}: no samples given"
        positive_stats[transition] = IcfStats.of(samples.positives)
        negative_stats[transition] = IcfStats.of(samples.negatives)
        counts[transition] = (int(samples.positives.size), int(samples.negatives.size))
        if transition in untrained:
            continue
        try:
            trained[transition] = train_threshold(samples, transition, method=method, seed=seed)
        except TrainingError as exc:
            untrained[transition] = str(exc)
        if compare:
            try:
                comparison[transition] = compare_classifiers(samples, transition, seed=seed)
            except TrainingError as exc:
                if transition in trained:
                    warnings.append(f"comparison failed: {exc}")
    thresholds = defaults.with_values(trained)
    for transition, value in trained.items():
        low, high = transition.pair.bounds_deg
        if not low <= value <= high:
            warnings.append(
                f"trained threshold {transition.value} = {value:.4g} lies outside Ω = "
                f"[{low:g}, {high:g}]; kept as trained"
            )
    return PopulationTraining(
        thresholds=thresholds,
        method=method,
        seed=seed,
        trained=trained,
        untrained=untrained,
        positive_stats=positive_stats,
        negative_stats=negative_stats,
        sample_counts=counts,
        comparison=comparison,
        warnings=warnings,
    )
