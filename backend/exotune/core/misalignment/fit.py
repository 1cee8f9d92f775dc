"""Fitting the mapping weights by least squares on paired gait cycles (paper eq. 3)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from .basis import (
    _MIN_SAMPLES,
    BASIS_TERMS,
    N_WEIGHTS,
    FloatArray,
    MisalignmentError,
    MisalignmentWeights,
    _signal,
    basis,
    derivatives,
    time_normalize,
)


@dataclass(frozen=True, eq=False)
class MisalignmentFit:
    """Result of ``fit_misalignment``: the weights and how well they align the cycles.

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

    weights: MisalignmentWeights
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
        raise MisalignmentError("give exactly one of sample_rate_hz and cycle_durations_s")
    if sample_rate_hz is not None:
        if not (math.isfinite(sample_rate_hz) and sample_rate_hz > 0):
            raise MisalignmentError(f"sample_rate_hz must be positive, got {sample_rate_hz}")
        return [float(sample_rate_hz)] * len(cycles_x)
    assert cycle_durations_s is not None
    if len(cycle_durations_s) != len(cycles_x):
        raise MisalignmentError(
            f"{len(cycles_x)} cycles but {len(cycle_durations_s)} cycle durations"
        )
    rates = []
    for i, (x, duration_s) in enumerate(zip(cycles_x, cycle_durations_s, strict=True)):
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise MisalignmentError(f"cycle {i}: duration must be positive, got {duration_s} s")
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


def fit_misalignment(
    cycles_x: Sequence[Any],
    cycles_t: Sequence[Any] | FloatArray,
    *,
    sample_rate_hz: float | None = None,
    cycle_durations_s: Sequence[float] | None = None,
    n_points: int = 101,
    source: str = "fitted",
) -> MisalignmentFit:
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
        Text stored in ``MisalignmentWeights.source``.

    Returns
    -------
    MisalignmentFit

    Raises
    ------
    MisalignmentError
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
        raise MisalignmentError(f"n_points must be at least {_MIN_SAMPLES}, got {n_points}")
    if len(cycles_x) == 0:
        raise MisalignmentError("no cycles to fit")
    if isinstance(cycles_t, np.ndarray) and cycles_t.ndim == 1:
        cycles_t = [cycles_t] * len(cycles_x)
    if len(cycles_t) != len(cycles_x):
        raise MisalignmentError(
            f"{len(cycles_x)} measured cycles but {len(cycles_t)} reference cycles"
        )
    xs = []
    for i, cycle in enumerate(cycles_x):
        try:
            x = _signal(cycle, "measured cycle")
        except MisalignmentError as exc:
            raise MisalignmentError(f"cycle {i}: {exc}") from None
        if x.size < _MIN_SAMPLES:
            raise MisalignmentError(
                f"cycle {i}: needs at least {_MIN_SAMPLES} samples, got {x.size}"
            )
        xs.append(x)
    rates = _cycle_rates_hz(xs, sample_rate_hz, cycle_durations_s)

    reference = []
    for i, t_raw in enumerate(cycles_t):
        try:
            reference.append(time_normalize(_signal(t_raw, "reference cycle"), n_points))
        except MisalignmentError as exc:
            raise MisalignmentError(f"reference cycle {i}: {exc}") from None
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
        raise MisalignmentError(f"{design.shape[0]} points are too few to fit {N_WEIGHTS} weights")

    norms = np.linalg.norm(design, axis=0)
    rank = int(np.linalg.matrix_rank(design))
    if rank == N_WEIGHTS:
        w_scaled, _, rank_scaled, _ = np.linalg.lstsq(design / norms, target, rcond=None)
        rank = min(rank, int(rank_scaled))
    if rank < N_WEIGHTS:
        raise MisalignmentError(
            f"the design matrix has rank {rank} < {N_WEIGHTS}: the cycles do not excite all "
            f"basis terms {BASIS_TERMS} independently (e.g. constant x gives ẋ = 0, a linear "
            "ramp gives ẍ = 0); use real, varied gait cycles"
        )
    weights = MisalignmentWeights(w=tuple(w_scaled / norms), source=source)

    measured_arr = np.vstack(measured)
    reference_arr = np.vstack(reference)
    mapped_arr = (design @ weights.vector).reshape(len(xs), n_points)
    return MisalignmentFit(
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
