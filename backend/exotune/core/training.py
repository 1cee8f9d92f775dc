"""ML-trained transition thresholds (paper section II-B, ARCHITECTURE 2.7).

Each transition is a binary classification problem on one ICF (``ICF_OF``): the
*positives* are the ICF values at ground-truth transition cycles of that type, the
*negatives* the ICF values at steady-state events of the source mode. A classifier
fitted on this 1-D feature has a decision boundary that is a single number, the
threshold the FSM compares against. Direction matters: for lower-bounded transitions
(W-S, W-SA, W-SD) the FSM fires when ICF > threshold, so the positives must lie
above the boundary; for upper-bounded ones (S-W, SA-W, SD-W) below.

Everything here works on arrays; extracting the ICF samples from trials happens elsewhere.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
import numpy.typing as npt
from sklearn.ensemble import GradientBoostingClassifier, RandomForestClassifier
from sklearn.linear_model import LogisticRegression
from sklearn.model_selection import train_test_split
from sklearn.naive_bayes import GaussianNB
from sklearn.neighbors import KNeighborsClassifier
from sklearn.svm import LinearSVC

from .types import ICF_OF, TRANSITIONS, ThresholdSet, Transition

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
Method = Literal["lr", "svm"]

#: Classifier families of the comparison table, in the paper's order of mention.
CLASSIFIERS: tuple[str, ...] = ("LR", "SVM", "KNN", "NB", "RF", "GB")
_LINEAR = frozenset({"LR", "SVM"})
_METHOD_NAMES: dict[str, str] = {"lr": "LR", "svm": "SVM"}


class TrainingError(ValueError):
    """A transition's samples cannot give a threshold (missing class, bad values, wrong side)."""


class _Classifier(Protocol):
    def fit(self, x: FloatArray, y: IntArray) -> Any: ...

    def predict(self, x: FloatArray) -> Any: ...


def _as_1d(values: Any, label: str) -> FloatArray:
    arr = np.array(values, dtype=np.float64)
    if arr.ndim != 1:
        raise ValueError(f"{label} must be a 1-D array of ICF values, got shape {arr.shape}")
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class IcfSamples:
    """The 1-D ICF samples of one transition.

    Attributes
    ----------
    positives
        ICF values at ground-truth transition cycles of this type (deg or deg/s).
    negatives
        ICF values at steady-state events of the transition's source mode.

    Both are stored as read-only float64 copies; they may be empty (training then
    refuses them with a clear message).
    """

    positives: FloatArray
    negatives: FloatArray

    def __post_init__(self) -> None:
        object.__setattr__(self, "positives", _as_1d(self.positives, "positives"))
        object.__setattr__(self, "negatives", _as_1d(self.negatives, "negatives"))


@dataclass(frozen=True)
class IcfStats:
    """Mean, sample standard deviation and count of ICF values.

    ``std`` uses ``ddof=1`` (the sample standard deviation). With fewer than two
    values it is nan; with no values the mean is nan too. Non-finite inputs
    propagate (nan in, nan out) rather than being dropped.
    """

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: Any) -> IcfStats:
        """Summarize 1-D ICF values."""
        arr = _as_1d(values, "values")
        n = int(arr.size)
        mean = float(np.mean(arr)) if n else math.nan
        std = float(np.std(arr, ddof=1)) if n >= 2 else math.nan
        return cls(mean=mean, std=std, n=n)

    def to_dict(self) -> dict[str, float | int | None]:
        """Return ``{"mean", "std", "n"}`` with nan as None."""
        return {"mean": _json_float(self.mean), "std": _json_float(self.std), "n": self.n}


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


def _json_float(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None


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
