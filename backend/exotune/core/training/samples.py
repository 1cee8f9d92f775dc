"""The inputs and summaries of training: ICF samples of one transition and their statistics."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class TrainingError(ValueError):
    """A transition's samples cannot give a threshold (missing class, bad values, wrong side)."""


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


def _json_float(value: float) -> float | None:
    value = float(value)
    return value if math.isfinite(value) else None
