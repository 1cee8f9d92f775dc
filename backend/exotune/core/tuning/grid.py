"""Grid search (GSA, paper section II-E): the objective on every point of a grid over Ω."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..types import Pair
from .bo_state import BoProgress, Point, ProgressCallback
from .result import trace_row

#: Grid step per pair (deg for the SA and SD pairs, deg/s for the S pair).
GRID_STEP: dict[Pair, float] = {
    Pair.SIT: 10.0,
    Pair.STAIR_ASCENT: 2.5,
    Pair.STAIR_DESCENT: 2.5,
}
#: J values closer than this to the minimum count as ties (summation round-off only).
TIE_TOLERANCE = 1e-12


def grid_axis(pair: Pair) -> np.ndarray:
    """Grid values of one threshold: Ω in ``GRID_STEP`` steps, both ends included."""
    low, high = pair.bounds_deg
    step = GRID_STEP[pair]
    count = round((high - low) / step) + 1
    return low + step * np.arange(count, dtype=np.float64)


@dataclass
class GridResult:
    """Outcome of :func:`grid_search`.

    ``j_grid[i_y, i_x]`` is J at ``(axis[i_x], axis[i_y])``: x is the pair's first
    threshold (walk → other), y the second. Points not evaluated (stopped early) are nan.
    """

    pair: Pair
    axis: np.ndarray
    j_grid: np.ndarray
    best: Point
    best_j: float
    trace: list[dict[str, Any]] = field(default_factory=list)
    stopped_early: bool = False

    @property
    def evaluations(self) -> int:
        """Number of grid points evaluated."""
        return int(np.count_nonzero(np.isfinite(self.j_grid)))


def grid_search(
    objective: Callable[[Point], float],
    pair: Pair,
    current: Point,
    *,
    on_iteration: ProgressCallback | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> GridResult:
    """Evaluate J on the full grid and return its minimum.

    Ties (within ``TIE_TOLERANCE``) go to the point nearest to ``current`` in
    Euclidean distance, then to the first in evaluation order (x outer, y inner).
    ``on_iteration`` and ``should_stop`` behave as in :func:`~.bo.run_bo`.

    Notes
    -----
    The evaluation is a plain loop over the grid: each J evaluation already
    costs only tens of microseconds (see ``benchmarks/bench_tuning.py``), and the
    loop keeps the exact semantics of the FSM replay that a vectorized version
    over thresholds would have to duplicate.
    """
    axis = grid_axis(pair)
    n = len(axis)
    j_grid = np.full((n, n), np.nan)
    trace: list[dict[str, Any]] = []
    best_j = math.inf
    best: Point = (float(axis[0]), float(axis[0]))
    stopped = False
    total = n * n
    for i_x, x in enumerate(axis.tolist()):
        for i_y, y in enumerate(axis.tolist()):
            if should_stop is not None and should_stop():
                stopped = True
                break
            j = float(objective((x, y)))
            j_grid[i_y, i_x] = j
            best_j = min(best_j, j)
            trace.append(trace_row(len(trace) + 1, (x, y), j, best_j, "grid"))
            if on_iteration is not None:
                best = _pick(axis, j_grid, current)
                progress = BoProgress(len(trace), total, (x, y), j, best_j, best, "grid")
                if on_iteration(progress) is False:
                    stopped = len(trace) < total
                    break
        if stopped:
            break
    if not trace:  # stopped before the first evaluation: nothing better than the current
        return GridResult(pair, axis, j_grid, current, math.nan, trace, stopped)
    best = _pick(axis, j_grid, current)
    return GridResult(pair, axis, j_grid, best, best_j, trace, stopped)


def _pick(axis: np.ndarray, j_grid: np.ndarray, current: Point) -> Point:
    """The minimum of the evaluated points, ties towards ``current``."""
    finite = np.isfinite(j_grid)
    j_min = float(np.min(j_grid[finite]))
    best: Point | None = None
    best_d = math.inf
    n = len(axis)
    for i_x in range(n):
        for i_y in range(n):
            j = j_grid[i_y, i_x]
            if not finite[i_y, i_x] or j - j_min > TIE_TOLERANCE:
                continue
            point = (float(axis[i_x]), float(axis[i_y]))
            d = math.hypot(point[0] - current[0], point[1] - current[1])
            if d < best_d:
                best, best_d = point, d
    assert best is not None
    return best
