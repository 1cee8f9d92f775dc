"""Human-exoskeleton misalignment mapping (paper eqs. 1-4, ARCHITECTURE 2.6).

The measured joint angle ``x`` is mapped to a corrected angle

    t = φ(x) · w,   φ = [1, x, ẋ, ẍ, x·ẋ, x·ẍ, ẋ·ẍ],

with ``w`` fitted by least squares to reference (literature) cycles. Units are
fixed and not normalized, as in the paper: x in deg, ẋ in deg/s, ẍ in deg/s². The
paper's Table II weights (``PAPER_TABLE_II``) only make sense in those units.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from .reference import load_curve

FloatArray = npt.NDArray[np.float64]
Task = Literal["walk", "stair_ascent", "stair_descent"]
Source = Literal["bovi2011", "reznick2021"]

#: Names of the basis terms, in the order of the weights.
BASIS_TERMS: tuple[str, ...] = ("1", "x", "xdot", "xddot", "x*xdot", "x*xddot", "xdot*xddot")
N_WEIGHTS = len(BASIS_TERMS)
_MIN_SAMPLES = 3  # np.gradient with edge_order=2 needs three samples


class MappingError(ValueError):
    """Mapping inputs that cannot be fitted or applied (empty, mismatched, NaN, degenerate)."""


@dataclass(frozen=True)
class MappingWeights:
    """The seven weights of the mapping and where they came from.

    Attributes
    ----------
    w
        ``(w0, …, w6)`` for the terms ``BASIS_TERMS``, in units that turn deg, deg/s and
        deg/s² into deg (w0 in deg, w1 dimensionless, w2 in s, …).
    source
        Free text: which data or publication the weights come from.
    """

    w: tuple[float, float, float, float, float, float, float]
    source: str = ""

    def __post_init__(self) -> None:
        values = tuple(self.w)
        if len(values) != N_WEIGHTS:
            raise MappingError(
                f"mapping weights need exactly {N_WEIGHTS} numbers, got {len(values)}"
            )
        for i, v in enumerate(values):
            if isinstance(v, bool) or not isinstance(v, int | float | np.floating | np.integer):
                raise MappingError(f"mapping weight w{i} must be a number, got {v!r}")
            if not math.isfinite(float(v)):
                raise MappingError(f"mapping weight w{i} must be finite, got {v!r}")
        object.__setattr__(self, "w", tuple(float(v) for v in values))
        object.__setattr__(self, "source", str(self.source))

    @property
    def vector(self) -> FloatArray:
        """The weights as a float64 array of shape (7,)."""
        return np.array(self.w, dtype=np.float64)

    def to_dict(self) -> dict[str, Any]:
        """Return ``{"w": [7 floats], "source": str}``."""
        return {"w": list(self.w), "source": self.source}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MappingWeights:
        """Parse ``to_dict`` output: ``w`` must be a list of exactly 7 finite numbers."""
        if not isinstance(data, Mapping):
            raise MappingError("mapping weights must be an object with 'w' and 'source'")
        unknown = set(data) - {"w", "source"}
        if unknown:
            raise MappingError(f"unknown mapping-weight keys: {sorted(unknown)}")
        if "w" not in data:
            raise MappingError("mapping weights lack 'w'")
        raw = data["w"]
        if isinstance(raw, str | bytes) or not isinstance(raw, Sequence):
            raise MappingError(f"'w' must be a list of {N_WEIGHTS} numbers, got {raw!r}")
        source = data.get("source", "")
        if not isinstance(source, str):
            raise MappingError(f"'source' must be a string, got {source!r}")
        return cls(w=tuple(raw), source=source)


#: The identity mapping, t = x.
IDENTITY = MappingWeights(w=(0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0), source="identity (t = x)")

#: The paper's trained weights (Table II): autonomyo hip angle, 12 W-SA cycles of 10
#: subjects against literature means; units deg, deg/s, deg/s², not normalized.
PAPER_TABLE_II = MappingWeights(
    w=(5.7, 6.7e-1, 3.3e-2, 3.1e-4, -4.6e-4, 5.7e-6, -2.5e-6),
    source="paper Table II (autonomyo, 12 W-SA cycles vs literature means)",
)


def _signal(values: Any, label: str) -> FloatArray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 1:
        raise MappingError(f"{label} must be 1-D, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MappingError(f"{label} contains NaN or infinite values")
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
        raise MappingError(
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
        raise MappingError(f"need at least {_MIN_SAMPLES} samples to differentiate, got {x.size}")
    if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
        raise MappingError(f"sample_rate_hz must be positive, got {sample_rate_hz}")
    dt_s = 1.0 / sample_rate_hz
    xdot = np.gradient(x, dt_s, edge_order=2)
    xddot = np.gradient(xdot, dt_s, edge_order=2)
    return xdot, xddot


def apply_mapping(x_deg: Any, sample_rate_hz: float, weights: MappingWeights) -> FloatArray:
    """Map a whole measured angle signal: t = φ(x, ẋ, ẍ) · w, derivatives from ``derivatives``.

    Parameters
    ----------
    x_deg
        Measured angle in deg, uniformly sampled.
    sample_rate_hz
        Sampling rate in Hz (sets the units of ẋ and ẍ, hence the meaning of the weights).
    weights
        The mapping weights, e.g. ``PAPER_TABLE_II`` or ``fit_mapping(...).weights``.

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
        raise MappingError(f"a cycle must be 1-D with at least 2 samples, got shape {arr.shape}")
    if arr.size == n_points:
        return arr.copy()
    return np.interp(np.linspace(0.0, 1.0, n_points), np.linspace(0.0, 1.0, arr.size), arr)


@dataclass(frozen=True, eq=False)
class MappingFit:
    """Result of ``fit_mapping``: the weights and how well they align the cycles.

    All cycles are time-normalized to ``n_points``. "before" is the measured angle x,
    "after" the mapped angle φ(x)·w, "reference" the target cycles t.

    Attributes
    ----------
    weights
        The fitted weights.
    n_cycles, n_points
        Number of cycles and points per normalized cycle.
    rank
        Rank of the design matrix (always 7 for a successful fit).
    rmse_before_deg, rmse_after_deg
        Root mean square of (x - t) and of (φw - t) over all points of all cycles. The
        fit minimizes the latter and the identity is one of its candidates, so after ≤ before.
    mean_mhf_before_deg, mean_mhf_after_deg, mean_mhf_reference_deg
        Mean over cycles of each cycle's maximum (maximum hip flexion).
    std_before_deg, std_after_deg, std_reference_deg
        Mean over the normalized time of the across-cycle sample standard deviation
        (``ddof=1``); nan with a single cycle. With one reference curve for all cycles
        the reference value is 0.
    measured_cycles_deg, mapped_cycles_deg, reference_cycles_deg
        The normalized cycles, shape ``(n_cycles, n_points)``, for plots.

    Notes
    -----
    The paper reports mean MHF 73.87 → 55.27° (reference 60.55°), std 17.48 → 11.95°
    (reference 10.49°) and an RMSE reduced by 3.61°. It does not define its "mean
    standard deviation across gait cycles" precisely; here it is the across-cycle
    spread described above.
    """

    weights: MappingWeights
    n_cycles: int
    n_points: int
    rank: int
    rmse_before_deg: float
    rmse_after_deg: float
    mean_mhf_before_deg: float
    mean_mhf_after_deg: float
    mean_mhf_reference_deg: float
    std_before_deg: float
    std_after_deg: float
    std_reference_deg: float
    measured_cycles_deg: FloatArray
    mapped_cycles_deg: FloatArray
    reference_cycles_deg: FloatArray

    @property
    def rmse_reduction_deg(self) -> float:
        """``rmse_before_deg - rmse_after_deg`` (the paper reports 3.61°)."""
        return self.rmse_before_deg - self.rmse_after_deg

    def to_dict(self) -> dict[str, Any]:
        """Return the weights and the scalar metrics as a JSON-ready dict (nan as None)."""
        scalars = {
            "rmse_before_deg": self.rmse_before_deg,
            "rmse_after_deg": self.rmse_after_deg,
            "rmse_reduction_deg": self.rmse_reduction_deg,
            "mean_mhf_before_deg": self.mean_mhf_before_deg,
            "mean_mhf_after_deg": self.mean_mhf_after_deg,
            "mean_mhf_reference_deg": self.mean_mhf_reference_deg,
            "std_before_deg": self.std_before_deg,
            "std_after_deg": self.std_after_deg,
            "std_reference_deg": self.std_reference_deg,
        }
        return {
            "weights": self.weights.to_dict(),
            "n_cycles": self.n_cycles,
            "n_points": self.n_points,
            "rank": self.rank,
            **{k: (v if math.isfinite(v) else None) for k, v in scalars.items()},
        }


def _rmse(a: FloatArray, b: FloatArray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def _mean_max(cycles: FloatArray) -> float:
    return float(np.mean(np.max(cycles, axis=1)))


def _across_cycle_std(cycles: FloatArray) -> float:
    if cycles.shape[0] < 2:
        return math.nan
    return float(np.mean(np.std(cycles, axis=0, ddof=1)))


def _cycle_rates_hz(
    cycles_x: Sequence[FloatArray],
    sample_rate_hz: float | None,
    cycle_durations_s: Sequence[float] | None,
) -> list[float]:
    """Sample rate of each cycle from the common rate or from each cycle's duration."""
    if (sample_rate_hz is None) == (cycle_durations_s is None):
        raise MappingError("give exactly one of sample_rate_hz and cycle_durations_s")
    if sample_rate_hz is not None:
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
            raise MappingError(f"sample_rate_hz must be positive, got {sample_rate_hz}")
        return [float(sample_rate_hz)] * len(cycles_x)
    assert cycle_durations_s is not None
    if len(cycle_durations_s) != len(cycles_x):
        raise MappingError(f"{len(cycles_x)} cycles but {len(cycle_durations_s)} cycle durations")
    rates = []
    for i, (x, duration_s) in enumerate(zip(cycles_x, cycle_durations_s, strict=True)):
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise MappingError(f"cycle {i}: duration must be positive, got {duration_s} s")
        rates.append((x.size - 1) / float(duration_s))
    return rates


#: A derivative whose largest magnitude is below this fraction of its natural scale
#: (range of x times the sample rate, or its square) is rounding noise, not signal.
_ROUNDING_FRACTION = 1e-9


def _flush_unexcited(
    derivs: list[tuple[FloatArray, FloatArray]], xs: list[FloatArray], rates: list[float]
) -> tuple[list[FloatArray], list[FloatArray]]:
    """Set ẋ (and ẍ) of all cycles to exactly 0 when they are zero up to rounding."""
    velocity = [d[0] for d in derivs]
    acceleration = [d[1] for d in derivs]
    velocity_scale = max(float(np.ptp(x)) for x in xs) * max(rates)
    acceleration_scale = velocity_scale * max(rates)
    if max(float(np.max(np.abs(v))) for v in velocity) <= _ROUNDING_FRACTION * velocity_scale:
        velocity = [np.zeros_like(v) for v in velocity]
        acceleration = [np.zeros_like(a) for a in acceleration]
    if max(float(np.max(np.abs(a))) for a in acceleration) <= (
        _ROUNDING_FRACTION * acceleration_scale
    ):
        acceleration = [np.zeros_like(a) for a in acceleration]
    return velocity, acceleration


def fit_mapping(
    cycles_x: Sequence[Any],
    cycles_t: Sequence[Any] | FloatArray,
    *,
    sample_rate_hz: float | None = None,
    cycle_durations_s: Sequence[float] | None = None,
    n_points: int = 101,
    source: str = "fitted",
) -> MappingFit:
    """Fit the mapping weights by least squares on paired gait cycles (paper eq. 3).

    Parameters
    ----------
    cycles_x
        Measured angle cycles in deg, each cut from one alignment event to the next
        (heel strike to heel strike for the Bovi references), any length ≥ 3.
    cycles_t
        Reference cycles in deg, one per measured cycle (any length ≥ 2), or a single 1-D
        array used as the reference for every cycle (e.g. ``reference_cycle()``).
    sample_rate_hz
        Sampling rate of the measured cycles; or give ``cycle_durations_s`` instead.
    cycle_durations_s
        Duration of each measured cycle from its first to its last sample, in seconds.
    n_points
        Points per time-normalized cycle (default 101, i.e. every 1 %).
    source
        Text stored in ``MappingWeights.source``.

    Returns
    -------
    MappingFit

    Raises
    ------
    MappingError
        No cycles, mismatched counts, NaN/inf, too few samples or points, or a
        rank-deficient design (the cycles do not excite all seven basis terms).

    Notes
    -----
    ẋ and ẍ are computed by ``derivatives`` on each raw cycle, at that cycle's real
    sample spacing (so they are in deg/s and deg/s²), and then x, ẋ, ẍ and t are
    resampled to ``n_points`` by linear interpolation. Differentiating after the
    resampling would instead amplify the kinks linear interpolation puts into x.
    Derivatives at the cut ends are one-sided (see ``derivatives``).

    The problem is solved with ``np.linalg.lstsq``, not the explicit inverse of eq. 3.
    The columns of φ span many orders of magnitude (1 vs ẋ·ẍ ~ 1e5), so they are
    scaled to unit norm for the solve and the weights are scaled back: an exact
    reparametrization, the returned weights are in the raw units as in the paper. Before
    the rank test, ẋ or ẍ that is zero up to rounding in every cycle (ẍ of linear ramps:
    below 1e-9 of range(x)·rate²) is set to exactly 0, so the column scaling cannot turn
    rounding noise into a spurious full rank.
    """
    if n_points < _MIN_SAMPLES:
        raise MappingError(f"n_points must be at least {_MIN_SAMPLES}, got {n_points}")
    if len(cycles_x) == 0:
        raise MappingError("no cycles to fit")
    if isinstance(cycles_t, np.ndarray) and cycles_t.ndim == 1:
        cycles_t = [cycles_t] * len(cycles_x)
    if len(cycles_t) != len(cycles_x):
        raise MappingError(f"{len(cycles_x)} measured cycles but {len(cycles_t)} reference cycles")
    xs = []
    for i, cycle in enumerate(cycles_x):
        try:
            x = _signal(cycle, "measured cycle")
        except MappingError as exc:
            raise MappingError(f"cycle {i}: {exc}") from None
        if x.size < _MIN_SAMPLES:
            raise MappingError(f"cycle {i}: needs at least {_MIN_SAMPLES} samples, got {x.size}")
        xs.append(x)
    rates = _cycle_rates_hz(xs, sample_rate_hz, cycle_durations_s)

    reference = []
    for i, t_raw in enumerate(cycles_t):
        try:
            reference.append(time_normalize(_signal(t_raw, "reference cycle"), n_points))
        except MappingError as exc:
            raise MappingError(f"reference cycle {i}: {exc}") from None
    measured = [time_normalize(x, n_points) for x in xs]
    velocity, acceleration = _flush_unexcited(
        [derivatives(x, rate_hz) for x, rate_hz in zip(xs, rates, strict=True)], xs, rates
    )
    design = np.vstack(
        [
            basis(xn, time_normalize(xd, n_points), time_normalize(xdd, n_points))
            for xn, xd, xdd in zip(measured, velocity, acceleration, strict=True)
        ]
    )
    target = np.concatenate(reference)
    if design.shape[0] < N_WEIGHTS:
        raise MappingError(f"{design.shape[0]} points are too few to fit {N_WEIGHTS} weights")

    norms = np.linalg.norm(design, axis=0)
    rank = int(np.linalg.matrix_rank(design))
    if rank == N_WEIGHTS:
        w_scaled, _, rank_scaled, _ = np.linalg.lstsq(design / norms, target, rcond=None)
        rank = min(rank, int(rank_scaled))
    if rank < N_WEIGHTS:
        raise MappingError(
            f"the design matrix has rank {rank} < {N_WEIGHTS}: the cycles do not excite all "
            f"basis terms {BASIS_TERMS} independently (e.g. constant x gives ẋ = 0, a linear "
            "ramp gives ẍ = 0); use real, varied gait cycles"
        )
    weights = MappingWeights(w=tuple(w_scaled / norms), source=source)

    measured_arr = np.vstack(measured)
    reference_arr = np.vstack(reference)
    mapped_arr = (design @ weights.vector).reshape(len(xs), n_points)
    return MappingFit(
        weights=weights,
        n_cycles=len(xs),
        n_points=n_points,
        rank=rank,
        rmse_before_deg=_rmse(measured_arr, reference_arr),
        rmse_after_deg=_rmse(mapped_arr, reference_arr),
        mean_mhf_before_deg=_mean_max(measured_arr),
        mean_mhf_after_deg=_mean_max(mapped_arr),
        mean_mhf_reference_deg=_mean_max(reference_arr),
        std_before_deg=_across_cycle_std(measured_arr),
        std_after_deg=_across_cycle_std(mapped_arr),
        std_reference_deg=_across_cycle_std(reference_arr),
        measured_cycles_deg=measured_arr,
        mapped_cycles_deg=mapped_arr,
        reference_cycles_deg=reference_arr,
    )


_REZNICK_INCLINES_DEG = (20, 25, 30, 35)


def reference_cycle(
    task: Task = "stair_ascent", source: Source = "bovi2011", *, incline_deg: int = 35
) -> FloatArray:
    """Return a normative mean thigh-angle cycle (deg) from the shipped package data.

    Parameters
    ----------
    task
        ``"stair_ascent"`` (default: the paper fits on W-SA cycles), ``"walk"`` or
        ``"stair_descent"``.
    source
        ``"bovi2011"``: young group, 101 points, 0 % = foot strike, so it pairs with cycles
        cut heel strike to heel strike. ``"reznick2021"``: stairs only, subject mean at
        ``incline_deg``, aligned so that sample 0 = MHF; the 150 stored samples cover
        0-99.33 % and the cycle is closed here by repeating sample 0 at 100 %, giving 151
        points that pair with cycles cut MHF to MHF.
    incline_deg
        Stair incline of the Reznick curve: 20, 25, 30 or 35 (ignored for Bovi).

    Returns
    -------
    ndarray
        The mean curve, read-only.

    Notes
    -----
    The default is Bovi stair ascent rather than Reznick, which the paper cites: the
    Reznick curves are MHF-aligned while cycles are usually cut at heel strikes, and
    Bovi's ascent MHF (60.15°) is close to the paper's reference value (60.55°), whereas
    Reznick's 20-35° stairs peak at 40-48°.
    """
    tasks = ("walk", "stair_ascent", "stair_descent")
    if task not in tasks:
        raise ValueError(f"unknown task {task!r}; use one of {list(tasks)}")
    if source == "bovi2011":
        curve = load_curve("bovi2011_thigh")[f"{task}_mean_deg"]
    elif source == "reznick2021":
        if task == "walk":
            raise ValueError("the Reznick 2021 reference data shipped here has stair curves only")
        if incline_deg not in _REZNICK_INCLINES_DEG:
            raise ValueError(f"incline_deg must be one of {_REZNICK_INCLINES_DEG}")
        key = f"thigh_{'i' if task == 'stair_ascent' else 'd'}{incline_deg}_deg"
        stored = load_curve("reznick2021_stair_thigh")[key]
        curve = np.append(stored, stored[0])
    else:
        raise ValueError(f"unknown reference source {source!r}; use 'bovi2011' or 'reznick2021'")
    out = np.array(curve, dtype=np.float64)
    out.setflags(write=False)
    return out
