"""One transition's threshold: the classifier families and the linear decision boundary.

The feature is standardized before fitting and the boundary mapped back to ICF units;
``train_threshold`` documents why. The comparison table (:mod:`.compare`) reuses the
design, the scaling and the classifier factory defined here.
"""

from __future__ import annotations

import math
from typing import Any, Literal, Protocol

import numpy as np
from sklearn.ensemble import GradientBoostingClassifier, RandomForestClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.naive_bayes import GaussianNB
from sklearn.neighbors import KNeighborsClassifier
from sklearn.svm import LinearSVC

from ..types import ICF_OF, Transition
from .samples import FloatArray, IcfSamples, IntArray, TrainingError

Method = Literal["lr", "svm"]

#: Classifier families of the comparison table, in the paper's order of mention.
CLASSIFIERS: tuple[str, ...] = ("LR", "SVM", "KNN", "NB", "RF", "GB")
_METHOD_NAMES: dict[str, str] = {"lr": "LR", "svm": "SVM"}


class _Classifier(Protocol):
    def fit(self, x: FloatArray, y: IntArray) -> Any: ...

    def predict(self, x: FloatArray) -> Any: ...


def _side(transition: Transition) -> str:
    return "above" if transition.lower_bounded else "below"


def _design(samples: IcfSamples, transition: Transition) -> tuple[FloatArray, IntArray]:
    """Stack the samples into ``x`` (ICF values) and ``y`` (1 = positive), validating them."""
    icf = ICF_OF[transition].value
    for label, values, what in (
        ("positives", samples.positives, f"ICF at {transition.value} transition cycles"),
        ("negatives", samples.negatives, f"ICF at steady {transition.source.value} events"),
    ):
        if values.size == 0:
            raise TrainingError(f"{transition.value}: no {label} ({what}); cannot train {icf}")
        bad = int(np.count_nonzero(~np.isfinite(values)))
        if bad:
            raise TrainingError(f"{transition.value}: {bad} {label} are not finite numbers")
    x = np.concatenate([samples.positives, samples.negatives])
    y = np.concatenate(
        [np.ones(samples.positives.size, np.int64), np.zeros(samples.negatives.size, np.int64)]
    )
    return x, y


def _scale(x_train: FloatArray, transition: Transition) -> tuple[float, float]:
    """Return the centre and spread used to standardize the feature."""
    centre = float(np.mean(x_train))
    spread = float(np.std(x_train))
    if not spread > 0:
        raise TrainingError(
            f"{transition.value}: all training samples have the same value ({centre:g}); "
            "the feature cannot separate the classes"
        )
    return centre, spread


def _column(x: FloatArray, centre: float, spread: float) -> FloatArray:
    return ((x - centre) / spread).reshape(-1, 1)


def _make(name: str, seed: int, n_train: int) -> tuple[_Classifier, str]:
    """Build one classifier family with the paper's settings (and a note if adapted)."""
    if name == "LR":
        return LogisticRegression(random_state=seed), ""
    if name == "SVM":
        return LinearSVC(random_state=seed), ""
    if name == "KNN":
        k = min(5, n_train)
        note = "" if k == 5 else f"k reduced to {k} (only {n_train} training samples)"
        return KNeighborsClassifier(n_neighbors=k), note
    if name == "NB":
        return GaussianNB(), ""
    if name == "RF":
        return RandomForestClassifier(n_estimators=30, min_samples_split=12, random_state=seed), ""
    if name == "GB":
        gb = GradientBoostingClassifier(
            n_estimators=100, learning_rate=0.1, min_samples_split=2, random_state=seed
        )
        return gb, ""
    raise ValueError(f"unknown classifier {name!r}; use one of {list(CLASSIFIERS)}")


def _linear_boundary(model: Any, centre: float, spread: float) -> tuple[float, float]:
    """Return ``(threshold, w)`` of a fitted linear model in original ICF units."""
    w_z = float(np.ravel(model.coef_)[0])
    b_z = float(np.ravel(model.intercept_)[0])
    if w_z == 0.0:
        return math.nan, 0.0
    # z = (x - centre) / spread, so w_z z + b_z = 0  <=>  x = centre - spread b_z / w_z.
    return centre - spread * b_z / w_z, w_z / spread


def _orientation_problem(transition: Transition, w: float, samples: IcfSamples) -> str:
    """Describe why a boundary with slope ``w`` does not fit the transition ('' if it does)."""
    expected = 1.0 if transition.lower_bounded else -1.0
    if w * expected > 0:
        return ""
    icf = ICF_OF[transition].value
    found = "no side (zero slope)" if w == 0 else ("below" if transition.lower_bounded else "above")
    return (
        f"{transition.value}: the {icf} samples do not separate in the expected direction: the "
        f"FSM fires when {icf} is {_side(transition)} the threshold, so the transition cycles "
        f"(positives, mean {np.mean(samples.positives):.4g}) must lie {_side(transition)} the "
        f"steady {transition.source.value} events (negatives, mean "
        f"{np.mean(samples.negatives):.4g}), but the fitted boundary puts them {found}"
    )


def train_threshold(
    samples: IcfSamples, transition: Transition, *, method: Method = "lr", seed: int = 0
) -> float:
    """Fit a linear classifier on one transition's ICF samples and return its threshold.

    Parameters
    ----------
    samples
        Positives (transition cycles) and negatives (steady-state events of the source mode).
    transition
        Which transition; fixes the expected side of the positives.
    method
        ``"lr"`` (``LogisticRegression``) or ``"svm"`` (``LinearSVC``), scikit-learn defaults.
    seed
        ``random_state`` of the classifier.

    Returns
    -------
    float
        The decision boundary ``-b / w`` in the ICF's units (deg or deg/s).

    Raises
    ------
    TrainingError
        A class is empty, a value is not finite, all values are equal, or the boundary
        puts the positives on the wrong side for this transition.

    Notes
    -----
    The model is fitted on all samples (the comparison table does the 90/10 split).
    The feature is standardized, ``z = (x - mean) / std``, before fitting, and the
    boundary is mapped back, ``x* = mean - std · b_z / w_z``; the orientation is kept
    because std > 0. Deviation from the paper, which used the defaults on raw values:
    ``LinearSVC`` penalizes its intercept, which on raw ICF values far from zero
    (ICF-1 ≈ 30-60°) pulls the boundary towards 0 and slows convergence; on a centred
    feature that bias vanishes. The regularization strength C = 1 then acts on the
    standardized slope, so the boundary differs slightly from a raw-value fit.
    Class weights are left at the default (unweighted), as in the paper.
    """
    if method not in _METHOD_NAMES:
        raise ValueError(f"method must be 'lr' or 'svm', got {method!r}")
    transition = Transition(transition)
    x, y = _design(samples, transition)
    centre, spread = _scale(x, transition)
    model, _ = _make(_METHOD_NAMES[method], seed, x.size)
    model.fit(_column(x, centre, spread), y)
    threshold, w = _linear_boundary(model, centre, spread)
    problem = _orientation_problem(transition, w, samples)
    if problem:
        raise TrainingError(problem)
    return float(threshold)
