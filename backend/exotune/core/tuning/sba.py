"""Statistics-based tuning (SBA, paper eq. 5, ARCHITECTURE 2.5).

``TH_new = TH_tr · (mean(ICF_new) ± std(ICF_new)) / (mean(ICF_tr) ± std(ICF_tr))``
with ``+`` for lower-bounded transitions (the ICF must exceed the threshold:
W-S, W-SA, W-SD) and ``−`` for upper-bounded ones (S-W, SA-W, SD-W).
``ICF_new`` are the subject's ICF values at its ground-truth transition cycles
(``icf_observations(...).positives``), ``ICF_tr`` the training population's.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib.resources import files
from typing import Any, Protocol

import numpy as np

from ..pipeline import ProcessedTrial, icf_observations
from ..types import Pair, ThresholdSet, Transition
from .result import TuningError

#: Fewest transition cycles of one type a subject needs for a standard deviation.
MIN_CYCLES = 2
#: A denominator ``|mean ± std|`` at or below this fraction of ``|mean| + std`` is "zero".
RELATIVE_ZERO = 1e-6


class MeanStd(Protocol):
    """Anything with ``mean``, ``std`` and ``n`` (e.g. ``training.IcfStats``)."""

    @property
    def mean(self) -> float: ...

    @property
    def std(self) -> float: ...

    @property
    def n(self) -> int: ...


@dataclass(frozen=True, slots=True)
class IcfSummary:
    """Mean, sample standard deviation (ddof=1) and count of ICF values."""

    mean: float
    std: float
    n: int

    @classmethod
    def of(cls, values: Sequence[float] | np.ndarray) -> IcfSummary:
        """Summarize ICF values (std nan with fewer than two)."""
        arr = np.asarray(values, dtype=np.float64)
        n = int(arr.size)
        mean = float(np.mean(arr)) if n else math.nan
        std = float(np.std(arr, ddof=1)) if n >= 2 else math.nan
        return cls(mean, std, n)


@dataclass(frozen=True)
class PopulationStats:
    """ICF statistics of a training population at its transition cycles, per transition."""

    exo_model: str
    stats: Mapping[Transition, IcfSummary]
    provenance: str = ""
    thresholds: Mapping[Transition, float] | None = None

    def training_threshold(self, transition: Transition) -> float:
        """``TH_tr`` of eq. 5: the threshold trained on this population (default: Table I)."""
        if self.thresholds is not None and transition in self.thresholds:
            return float(self.thresholds[transition])
        try:
            return ThresholdSet.default(self.exo_model)[transition]
        except ValueError:
            raise TuningError(
                f"{transition.value}: the population statistics name no training threshold "
                f"and {self.exo_model!r} has no Table I default"
            ) from None

    @classmethod
    def from_training(
        cls, exo_model: str, positive_stats: Mapping[Transition, MeanStd], provenance: str = ""
    ) -> PopulationStats:
        """Take the positives' statistics of a population training run."""
        stats = {
            Transition(t): IcfSummary(float(s.mean), float(s.std), int(s.n))
            for t, s in positive_stats.items()
        }
        return cls(exo_model, stats, provenance)

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON shape of the packaged statistics files."""
        return {
            "exo_model": self.exo_model,
            "provenance": self.provenance,
            "thresholds": (
                None
                if self.thresholds is None
                else {t.value: float(v) for t, v in self.thresholds.items()}
            ),
            "stats": {
                t.value: {"mean": s.mean, "std": s.std, "n": s.n} for t, s in self.stats.items()
            },
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PopulationStats:
        """Parse the JSON shape of ``to_dict`` (extra keys such as ``seed`` are ignored)."""
        try:
            raw = data["stats"]
            stats = {
                Transition(k): IcfSummary(float(v["mean"]), float(v["std"]), int(v["n"]))
                for k, v in raw.items()
            }
            raw_th = data.get("thresholds")
            thresholds = (
                None if raw_th is None else {Transition(k): float(v) for k, v in raw_th.items()}
            )
            return cls(str(data["exo_model"]), stats, str(data.get("provenance", "")), thresholds)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"malformed population ICF statistics: {exc}") from None


def population_stats(exo_model: str) -> PopulationStats:
    """Load the packaged population ICF statistics of ``ewalk`` or ``autonomyo``.

    Each file states where its numbers come from in its ``provenance`` field.
    """
    key = exo_model.strip().lower()
    resource = files("exotune.core.tuning") / "data" / f"population_icf_{key}.json"
    if not resource.is_file():
        raise TuningError(f"no population ICF statistics are shipped for exoskeleton {exo_model!r}")
    return PopulationStats.from_dict(json.loads(resource.read_text(encoding="utf-8")))


def sba_threshold(
    th_tr: float, new: MeanStd, tr: MeanStd, *, lower_bounded: bool, label: str = "threshold"
) -> float:
    """Apply eq. 5 to one threshold.

    Raises
    ------
    TuningError
        When a statistic is not a finite number, the denominator is (relatively)
        zero, or numerator and denominator differ in sign (the threshold would
        change sign, i.e. the rule would be inverted).
    """
    sign = 1.0 if lower_bounded else -1.0
    values = (new.mean, new.std, tr.mean, tr.std)
    if not all(math.isfinite(v) for v in values):
        raise TuningError(f"{label}: the ICF statistics are not all finite numbers")
    numerator = new.mean + sign * new.std
    denominator = tr.mean + sign * tr.std
    op = "+" if lower_bounded else "−"
    if abs(denominator) <= RELATIVE_ZERO * (abs(tr.mean) + abs(tr.std)):
        raise TuningError(
            f"{label}: the population's mean {op} std is {denominator:.3g}, about zero, "
            "so the statistics-based formula cannot scale this threshold"
        )
    if numerator * denominator < 0:
        raise TuningError(
            f"{label}: the subject's mean {op} std ({numerator:.3g}) and the population's "
            f"({denominator:.3g}) have opposite signs; scaling would invert the threshold"
        )
    return th_tr * numerator / denominator


@dataclass(frozen=True)
class SbaEstimate:
    """The SBA thresholds of one pair and the subject statistics they came from."""

    pair: Pair
    values: tuple[float, float]
    subject: Mapping[Transition, IcfSummary]


def sba_estimate(
    trials: Sequence[ProcessedTrial],
    pair: Pair,
    population: PopulationStats,
) -> SbaEstimate:
    """Scale the population's trained thresholds with eq. 5 from the subject's labelled trials.

    Parameters
    ----------
    trials
        The subject's labelled trials (training trials).
    pair
        The pair to tune.
    population
        ``ICF_tr`` statistics per transition and the thresholds ``TH_tr`` trained on the
        same population (:meth:`PopulationStats.training_threshold`).

    Notes
    -----
    ``TH_tr`` is the population's threshold, never the subject's current one: scaling the
    current set would compound on every re-run (10.37 → 4.42 → 1.88 for W-SD in a review).

    Raises
    ------
    TuningError
        Fewer than ``MIN_CYCLES`` transition cycles of a transition, missing or
        degenerate statistics (see :func:`sba_threshold`), or a result outside Ω:
        only thresholds inside the search space may be proposed to a device, so
        the estimate is refused rather than clipped.
    """
    low, high = pair.bounds_deg
    out: list[float] = []
    subject: dict[Transition, IcfSummary] = {}
    for transition in pair.transitions:
        positives = icf_observations(trials, transition).positives
        new = IcfSummary.of(positives)
        subject[transition] = new
        if new.n < MIN_CYCLES:
            raise TuningError(
                f"{transition.value}: the subject has {new.n} detected transition cycle(s); "
                f"statistics-based tuning needs at least {MIN_CYCLES}"
            )
        tr = population.stats.get(transition)
        if tr is None:
            raise TuningError(f"{transition.value}: no population ICF statistics")
        value = sba_threshold(
            population.training_threshold(transition),
            new,
            tr,
            lower_bounded=transition.lower_bounded,
            label=transition.value,
        )
        if not low <= value <= high:
            raise TuningError(
                f"{transition.value}: the statistics-based threshold {value:.4g} lies outside "
                f"the search space [{low:g}, {high:g}]; it is not proposed"
            )
        out.append(value)
    return SbaEstimate(pair, (out[0], out[1]), subject)
