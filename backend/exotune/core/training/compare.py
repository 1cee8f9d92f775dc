"""The classifier comparison table: six families per transition, test accuracy, threshold."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from sklearn.model_selection import train_test_split

from ..types import Transition
from .samples import FloatArray, IcfSamples, IntArray, _json_float
from .threshold import (
    CLASSIFIERS,
    _Classifier,
    _column,
    _design,
    _linear_boundary,
    _make,
    _orientation_problem,
    _scale,
)

_LINEAR = frozenset({"LR", "SVM"})


@dataclass(frozen=True)
class ClassifierResult:
    """One row of the classifier comparison table.

    Attributes
    ----------
    classifier
        Family name, one of ``CLASSIFIERS``.
    transition
        The transition the classifier separates.
    accuracy_pct
        Accuracy on the held-out test split (or on the training data, see ``stratified``).
    threshold
        The 1-D decision boundary in ICF units, or nan when the model does not have a
        single threshold in the transition's direction (``note`` says why).
    n_train, n_test
        Sizes of the training and test sets.
    stratified
        False when the samples were too few for a stratified split; the model was then
        trained and scored on all samples, so ``accuracy_pct`` is a training accuracy.
    note
        Empty, or what went wrong / what was adapted.
    """

    classifier: str
    transition: Transition
    accuracy_pct: float
    threshold: float
    n_train: int
    n_test: int
    stratified: bool
    note: str = ""

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-ready dict (nan as None)."""
        return {
            "classifier": self.classifier,
            "transition": self.transition.value,
            "accuracy_pct": _json_float(self.accuracy_pct),
            "threshold": _json_float(self.threshold),
            "n_train": self.n_train,
            "n_test": self.n_test,
            "stratified": self.stratified,
            "note": self.note,
        }


def _split(
    x: FloatArray, y: IntArray, *, seed: int, test_fraction: float
) -> tuple[FloatArray, FloatArray, IntArray, IntArray, bool, str]:
    """Stratified train/test split, or all samples for both when there are too few."""
    try:
        x_tr, x_te, y_tr, y_te = train_test_split(
            x, y, test_size=test_fraction, stratify=y, random_state=seed
        )
        if np.unique(y_tr).size == 2 and y_te.size > 0:
            return x_tr, x_te, y_tr, y_te, True, ""
    except ValueError:
        pass
    n_pos = int(np.count_nonzero(y))
    note = (
        f"too few samples for a stratified {1 - test_fraction:.0%}/{test_fraction:.0%} split "
        f"({n_pos} positives, {y.size - n_pos} negatives): trained and scored on all samples"
    )
    return x, x, y, y, False, note


def _scan_threshold(
    model: _Classifier,
    transition: Transition,
    grid: FloatArray,
    centre: float,
    spread: float,
) -> tuple[float, str]:
    """Find the single flip of ``predict`` along ``grid`` in the transition's direction."""
    ordered = grid if transition.lower_bounded else grid[::-1]
    pred = np.asarray(model.predict(_column(ordered, centre, spread))).astype(np.int64)
    flips = np.flatnonzero(pred[1:] != pred[:-1])
    if flips.size == 0:
        label = "positive" if pred[0] == 1 else transition.source.value
        return math.nan, f"prediction never flips between the data's min and max (always {label})"
    if flips.size > 1:
        return math.nan, f"not a single threshold: the prediction flips {flips.size} times"
    if pred[0] == 1:
        return math.nan, (
            f"the prediction flips in the wrong direction: positives are predicted "
            f"{'below' if transition.lower_bounded else 'above'} the boundary"
        )
    k = int(flips[0])
    return float(0.5 * (ordered[k] + ordered[k + 1])), ""


def compare_classifiers(
    samples: IcfSamples,
    transition: Transition,
    *,
    seed: int = 0,
    test_fraction: float = 0.1,
    grid_points: int = 4001,
) -> list[ClassifierResult]:
    """Train the six classifier families on one transition and tabulate them.

    Parameters
    ----------
    samples
        Positives and negatives of the transition.
    transition
        Which transition; fixes the direction in which a threshold must fire.
    seed
        Seed of the split and of the classifiers that use randomness.
    test_fraction
        Share of the samples held out for the test accuracy (paper: 10 %).
    grid_points
        Resolution of the threshold scan for the non-linear models.

    Returns
    -------
    list of ClassifierResult
        One row per family, in the order of ``CLASSIFIERS``: LR and linear SVM (sklearn
        defaults), KNN (k = 5, Euclidean), Gaussian NB, RF (30 trees, min_samples_split 12),
        GB (100 trees, learning rate 0.1, min_samples_split 2).

    Raises
    ------
    TrainingError
        A class is empty, a value is not finite, or all values are equal.

    Notes
    -----
    The split is stratified and seeded; with too few samples per class the models are
    trained and scored on all samples and each row says so (``stratified`` False). The
    feature is standardized on the training split, as in ``train_threshold``. Linear
    models report ``-b / w`` mapped back to ICF units (nan with a note if the slope has the
    wrong sign for the transition). The others are scanned on a uniform grid from the
    data's min to max, walking in the direction the FSM fires (upwards for lower-bounded,
    downwards for upper-bounded transitions); the threshold is the midpoint between the
    last grid point predicted as the source mode and the first predicted positive. No
    flip, several flips, or a flip the wrong way gives nan and a note.
    """
    if not 0.0 < test_fraction < 1.0:
        raise ValueError(f"test_fraction must lie in (0, 1), got {test_fraction}")
    if grid_points < 2:
        raise ValueError("grid_points must be at least 2")
    transition = Transition(transition)
    x, y = _design(samples, transition)
    _scale(x, transition)  # refuse constant data before splitting
    x_tr, x_te, y_tr, y_te, stratified, split_note = _split(
        x, y, seed=seed, test_fraction=test_fraction
    )
    centre, spread = _scale(x_tr, transition)
    grid = np.linspace(float(np.min(x)), float(np.max(x)), grid_points)
    results = []
    for name in CLASSIFIERS:
        model, note = _make(name, seed, x_tr.size)
        model.fit(_column(x_tr, centre, spread), y_tr)
        pred = np.asarray(model.predict(_column(x_te, centre, spread)))
        accuracy = 100.0 * float(np.mean(pred == y_te))
        if name in _LINEAR:
            threshold, w = _linear_boundary(model, centre, spread)
            problem = _orientation_problem(transition, w, samples)
            if problem:
                threshold, scan_note = math.nan, problem
            else:
                scan_note = ""
        else:
            threshold, scan_note = _scan_threshold(model, transition, grid, centre, spread)
        notes = "; ".join(n for n in (split_note, note, scan_note) if n)
        results.append(
            ClassifierResult(
                classifier=name,
                transition=transition,
                accuracy_pct=accuracy,
                threshold=threshold,
                n_train=int(x_tr.size),
                n_test=int(x_te.size),
                stratified=stratified,
                note=notes,
            )
        )
    return results
