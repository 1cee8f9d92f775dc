"""The mapping itself: weights, the basis φ, derivatives, and applying t = φ(x) · w."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

#: Names of the basis terms, in the order of the weights.
BASIS_TERMS: tuple[str, ...] = ("1", "x", "xdot", "xddot", "x*xdot", "x*xddot", "xdot*xddot")
N_WEIGHTS = len(BASIS_TERMS)
_MIN_SAMPLES = 3  # np.gradient with edge_order=2 needs three samples


class MisalignmentError(ValueError):
    """Mapping inputs that cannot be fitted or applied (empty, mismatched, NaN, degenerate)."""


@dataclass(frozen=True)
class MisalignmentWeights:
    """The seven weights of the mapping and where they came from.

    Attributes
    ----------
    w
        ``(w0, …, w6)`` for the terms ``BASIS_TERMS``, in units that turn deg, deg/s and
        deg/s² into deg (w0 in deg, w1 dimensionless, w2 in s, …).
    source
        Free text: which data or publication the weights come from.
    exo_model
        The exoskeleton whose angles they were fitted on (None: not known). A mapping
        learns how one exoskeleton's sensor sits on the thigh; it does not carry over to
        another (Table II, fitted on autonomyo, lost detections on simulated eWalk subjects).
    """

    w: tuple[float, float, float, float, float, float, float]
    source: str = ""
    exo_model: str | None = None

    def __post_init__(self) -> None:
        values = tuple(self.w)
        if len(values) != N_WEIGHTS:
            raise MisalignmentError(
                f"mapping weights need exactly {N_WEIGHTS} numbers, got {len(values)}"
            )
        for i, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
                raise MisalignmentError(f"mapping weight w{i} must be a number, got {v!r}")
            if not math.isfinite(float(v)):
                raise MisalignmentError(f"mapping weight w{i} must be finite, got {v!r}")
        object.__setattr__(self, "w", tuple(float(v) for v in values))
        object.__setattr__(self, "source", str(self.source))
        if self.exo_model is not None and not isinstance(self.exo_model, str):
            raise MisalignmentError(f"'exo_model' must be a string, got {self.exo_model!r}")

    @property
    def vector(self) -> FloatArray:
        """The weights as a float64 array of shape (7,)."""
        return np.array(self.w, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        """Return ``{"w": [7 floats], "source": str, "exo_model": str | None}``."""
        return {"w": list(self.w), "source": self.source, "exo_model": self.exo_model}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MisalignmentWeights:
        """Parse ``to_dict`` output: ``w`` must be a list of exactly 7 finite numbers."""
        if not isinstance(data, Mapping):
            raise MisalignmentError("mapping weights must be an object with 'w' and 'source'")
        unknown = set(data) - {"w", "source", "exo_model"}
        if unknown:
            raise MisalignmentError(f"unknown mapping-weight keys: {sorted(unknown)}")
        if "w" not in data:
            raise MisalignmentError("mapping weights lack 'w'")
        raw = data["w"]
        if isinstance(raw, str | bytes) or not isinstance(raw, Sequence):
            raise MisalignmentError(f"'w' must be a list of {N_WEIGHTS} numbers, got {raw!r}")
        source = data.get("source", "")
        if not isinstance(source, str):
            raise MisalignmentError(f"'source' must be a string, got {source!r}")
        return cls(w=tuple(raw), source=source, exo_model=data.get("exo_model"))


#: The identity mapping, t = x.
IDENTITY = MisalignmentWeights(w=(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0), source="identity (t = x)")

#: The paper's trained weights (Table II): autonomyo hip angle, 12 W-SA cycles of 10
#: subjects against literature means; units deg, deg/s, deg/s², not normalized.
PAPER_TABLE_II = MisalignmentWeights(
    w=(5.7, 6.7e-1, 3.3e-2, 3.1e-4, -4.6e-4, 5.7e-6, -2.5e-6),
    source="paper Table II (autonomyo, 12 W-SA cycles vs literature means)",
    exo_model="autonomyo",
)


def _signal(values: Any, label: str) -> FloatArray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise MisalignmentError(f"{label} must be 1-D, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MisalignmentError(f"{label} contains NaN or infinite values")
    return arr


def basis(x_deg: Any, xdot_deg_s: Any, xddot_deg_s2: Any) -> FloatArray:
    """Evaluate the basis φ = [1, x, ẋ, ẍ, x·ẋ, x·ẍ, ẋ·ẍ] sample by sample.

    Parameters
    ----------
    x_deg, xdot_deg_s, xddot_deg_s2
        Angle (deg), velocity (deg/s) and acceleration (deg/s²), 1-D of equal length.

    Returns
    -------
    ndarray, shape (n, 7)
        One row per sample, columns in the order of ``BASIS_TERMS``.
    """
    x = _signal(x_deg, "x_deg")
    xd = _signal(xdot_deg_s, "xdot_deg_s")
    xdd = _signal(xddot_deg_s2, "xddot_deg_s2")
    if not x.shape == xd.shape == xdd.shape:
        raise MisalignmentError(
            f"x, ẋ and ẍ must have the same length, got {x.size}, {xd.size}, {xdd.size}"
        )
    return np.column_stack([np.ones_like(x), x, xd, xdd, x * xd, x * xdd, xd * xdd])


def derivatives(x_deg: Any, sample_rate_hz: float) -> tuple[FloatArray, FloatArray]:
    """Return velocity (deg/s) and acceleration (deg/s²) of a uniformly sampled angle.

    Parameters
    ----------
    x_deg
        Angle in deg, 1-D, at least 3 samples.
    sample_rate_hz
        Sampling rate in Hz.

    Returns
    -------
    xdot_deg_s, xddot_deg_s2
        ``np.gradient`` of x, and ``np.gradient`` of that, with ``edge_order=2``: second-order
        central differences inside, second-order one-sided differences at both ends (exact
        for quadratics, so a linear ramp gives ẍ = 0 everywhere).

    Notes
    -----
    Central differences use the next sample, so this is **not causal**: it is meant for
    offline fitting of cut cycles and offline application to recorded signals. The
    device's online pipeline differentiates causally (ARCHITECTURE 2.1) and would see
    slightly delayed, filtered derivatives. No low-pass is applied; smooth noisy data first.
    """
    x = _signal(x_deg, "x_deg")
    if x.size < _MIN_SAMPLES:
        raise MisalignmentError(
            f"need at least {_MIN_SAMPLES} samples to differentiate, got {x.size}"
        )
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise MisalignmentError(f"sample_rate_hz must be positive, got {sample_rate_hz}")
    dt_s = 1.0 / sample_rate_hz
    xdot = np.gradient(x, dt_s, edge_order=2)
    xddot = np.gradient(xdot, dt_s, edge_order=2)
    return xdot, xddot


def apply_misalignment(
    x_deg: Any, sample_rate_hz: float, weights: MisalignmentWeights
) -> FloatArray:
    """Map a whole measured angle signal: t = φ(x, ẋ, ẍ) · w, derivatives from ``derivatives``.

    Parameters
    ----------
    x_deg
        Measured angle in deg, uniformly sampled.
    sample_rate_hz
        Sampling rate in Hz (sets the units of ẋ and ẍ, hence the meaning of the weights).
    weights
        The mapping weights, e.g. ``PAPER_TABLE_II`` or ``fit_misalignment(...).weights``.

    Returns
    -------
    ndarray
        The corrected angle in deg, same length as ``x_deg``.
    """
    xdot, xddot = derivatives(x_deg, sample_rate_hz)
    return basis(x_deg, xdot, xddot) @ weights.vector


def time_normalize(values: Any, n_points: int = 101) -> FloatArray:
    """Resample a cycle to ``n_points`` points over 0-100 % by linear interpolation.

    The first and last samples are kept at 0 % and 100 %; a cycle that already has
    ``n_points`` samples is returned unchanged (as a copy).
    """
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1 or arr.size < 2:
        raise MisalignmentError(
            f"a cycle must be 1-D with at least 2 samples, got shape {arr.shape}"
        )
    if arr.size == n_points:
        return arr.copy()
    return np.interp(np.linspace(0.0, 1.0, n_points), np.linspace(0.0, 1.0, arr.size), arr)
