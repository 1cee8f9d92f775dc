"""Serializable BO state: settings, observations, progress (the optimizer is rebuilt from it)."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from ..types import Pair
from .result import TuningError

Point = tuple[float, float]
#: Where an evaluated point came from.
SOURCES = ("current", "sba", "initial", "model", "manual", "grid")


@dataclass(frozen=True)
class BoConfig:
    """Settings of one BO run.

    Attributes
    ----------
    pair
        The pair being tuned; the search space is ``pair.bounds_deg`` for both thresholds.
    iterations
        Total objective evaluations, warm-start and initial points included.
    n_initial_points
        Evaluations before the surrogate is used, warm-start points included
        (raised to the number of warm-start points if smaller); the rest of
        them are Halton points with a seeded random skip.
    seed
        Seeds the initial points, the GP fit and the acquisition sampling.
    kappa
        LCB exploration weight (1.0 is the paper's k = 0.5).
    acq_optimizer, acq_points
        How the acquisition is minimized: ``"lbfgs"`` (skopt's default for a GP)
        started from the best of ``acq_points`` random points, or ``"sampling"``,
        the best of those points.
    length_scale, length_scale_bounds, noise_level, noise_level_bounds
        Kernel start values and bounds; lengths are in units of the search
        space normalized to [0, 1], the noise in units of the normalized J.

    Notes
    -----
    The RBF length scale is capped at 0.15 of Ω. J is piecewise constant, with
    steps wherever a threshold crosses an ICF value, and its good region is a few
    degrees wide. With longer length scales the GP extrapolated smoothly, became
    confident everywhere, and LCB (kappa = 1) kept sampling one corner of Ω:
    on 24 simulated outlier runs BO then reached the grid minimum in 19; with the
    cap, in 34 of 36 (two cohorts, three seeds each). On 24 simulated outlier
    subjects × 3 seeds with the SBA warm start, L-BFGS on the acquisition reached
    it in 65 of 72 runs against 61 of 72 for sampling alone; most misses are
    misaligned subjects, whose good region is a narrow ridge.
    """

    pair: Pair
    iterations: int = 30
    n_initial_points: int = 5
    seed: int = 0
    kappa: float = 1.0
    acq_optimizer: str = "lbfgs"
    acq_points: int = 10000
    length_scale: float = 0.1
    length_scale_bounds: tuple[float, float] = (1e-2, 0.15)
    noise_level: float = 1e-2
    noise_level_bounds: tuple[float, float] = (1e-6, 1e0)

    def __post_init__(self) -> None:
        if self.iterations < 1:
            raise TuningError(f"iterations must be at least 1, got {self.iterations}")
        if self.n_initial_points < 1:
            raise TuningError(f"n_initial_points must be at least 1, got {self.n_initial_points}")
        if not self.kappa >= 0:
            raise TuningError(f"kappa must be non-negative, got {self.kappa}")
        if self.acq_optimizer not in ("sampling", "lbfgs"):
            raise TuningError(
                f"acq_optimizer must be 'sampling' or 'lbfgs', got {self.acq_optimizer!r}"
            )

    def to_dict(self) -> dict[str, Any]:
        """Return the settings as plain JSON values."""
        out = asdict(self)
        out["pair"] = self.pair.value
        out["length_scale_bounds"] = list(self.length_scale_bounds)
        out["noise_level_bounds"] = list(self.noise_level_bounds)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BoConfig:
        """Parse ``to_dict`` output."""
        values = dict(data)
        values["pair"] = Pair.parse(str(values["pair"]))
        for key in ("length_scale_bounds", "noise_level_bounds"):
            if key in values:
                low, high = values[key]
                values[key] = (float(low), float(high))
        return cls(**values)


@dataclass(frozen=True)
class Observation:
    """One evaluated point: the pair's thresholds, J there and where the point came from."""

    x: Point
    y: float
    source: str


@dataclass(frozen=True)
class BoState:
    """Everything needed to rebuild an optimizer: settings, warm-start points, history."""

    config: BoConfig
    warm_start: tuple[tuple[Point, str], ...] = ()
    history: tuple[Observation, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-ready dict."""
        return {
            "config": self.config.to_dict(),
            "warm_start": [{"x": list(x), "source": s} for x, s in self.warm_start],
            "history": [{"x": list(o.x), "y": o.y, "source": o.source} for o in self.history],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BoState:
        """Parse ``to_dict`` output."""
        try:
            config = BoConfig.from_dict(data["config"])
            warm = tuple((as_point(w["x"]), str(w["source"])) for w in data.get("warm_start", []))
            history = tuple(
                Observation(as_point(h["x"]), float(h["y"]), str(h["source"]))
                for h in data.get("history", [])
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise TuningError(f"stored optimizer state is malformed: {exc}") from None
        return cls(config, warm, history)


@dataclass(frozen=True)
class BoProgress:
    """What the progress callback receives after every evaluation."""

    iteration: int
    total: int
    thresholds_tried: Point
    j: float
    best_j: float
    best_thresholds: Point
    source: str = "model"


def as_point(values: Sequence[float]) -> Point:
    """Two thresholds as a tuple of floats."""
    values = list(values)
    if len(values) != 2:
        raise TuningError(f"a point of a pair has two thresholds, got {values}")
    return (float(values[0]), float(values[1]))


ProgressCallback = Callable[[BoProgress], bool | None]
