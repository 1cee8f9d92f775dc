"""A flat optimum of J resolves to its most robust point, never an edge (ARCHITECTURE 2.9).

J counts samples and switches of an FSM that compares event ICFs with thresholds, so it is
piecewise constant in the two thresholds: it changes only where a threshold crosses one of
the subject's own ICF values. On a few training trials the minimum is therefore often a
wide plateau, and which point of it an optimizer returns is an accident — a Halton point of
BO's initial design, the first grid node of GSA — often on the plateau's edge, right next to
an ICF value of the subject. New trials scatter those values, and a threshold on the edge is
crossed by them: a stair MHF of 40.9° against an SA-W of 41.5° drops the FSM to walk
mid-stair. The centre of the plateau has the largest margin to those values.

:func:`robust_point` evaluates J on a fine grid over Ω (one evaluation is microseconds:
:class:`~.objective.Objective` replays events, not samples), takes the near-optimal
region — every point within ``REL_TOLERANCE`` of the best J seen — and returns its point
farthest from the region's edge (a Euclidean distance transform; Ω's border counts as an
edge), ties broken by the distance to the method's best point.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from ..types import Pair
from .bo_state import Point

#: Fine-grid step per pair (deg for the SA and SD pairs, deg/s for the S pair).
FINE_STEP: dict[Pair, float] = {
    Pair.SIT: 0.5,
    Pair.STAIR_ASCENT: 0.25,
    Pair.STAIR_DESCENT: 0.25,
}
#: Points whose J is within this fraction of the best J (plus round-off) are near-optimal.
REL_TOLERANCE = 0.01
ABS_TOLERANCE = 1e-9


@dataclass(frozen=True)
class RobustChoice:
    """Where in the near-optimal region the thresholds were put, and how wide it is.

    Attributes
    ----------
    point, j
        The chosen pair of thresholds and its J.
    margin
        Distance (deg, or deg/s for the S pair) from ``point`` to the nearest point outside
        the near-optimal region or Ω: how far a new trial's ICF may move before J changes.
    extent
        Width of the connected near-optimal region along each threshold (same unit; the
        grid cells it covers, so a single grid point is one step wide).
    moved
        True when ``point`` differs from the method's best point.
    evaluations
        Grid points evaluated.
    """

    point: Point
    j: float
    margin: float
    extent: tuple[float, float]
    moved: bool
    evaluations: int

    def note(self, pair: Pair, method_point: Point) -> str:
        """One sentence for the result's notes."""
        go, back = pair.transitions
        region = f"{self.extent[0]:.3g} × {self.extent[1]:.3g}"
        if not self.moved:
            return (
                f"J's near-optimal region around {go.value} {method_point[0]:.4g}, "
                f"{back.value} {method_point[1]:.4g} is {region} wide; kept its centre "
                f"(margin {self.margin:.3g} to its edge)"
            )
        return (
            f"J is within {100 * REL_TOLERANCE:g} % of its minimum over a region {region} wide; "
            f"chose its centre {go.value} {self.point[0]:.4g}, {back.value} {self.point[1]:.4g} "
            f"(margin {self.margin:.3g} to its edge) instead of the search's edge point "
            f"{method_point[0]:.4g}, {method_point[1]:.4g}"
        )


def fine_axis(pair: Pair) -> np.ndarray:
    """Fine-grid values of one threshold: Ω in ``FINE_STEP`` steps, both ends included."""
    low, high = pair.bounds_deg
    step = FINE_STEP[pair]
    return low + step * np.arange(round((high - low) / step) + 1, dtype=np.float64)


def j_surface(objective: Callable[[Point], float], pair: Pair) -> tuple[np.ndarray, np.ndarray]:
    """J on the fine grid: ``(axis, j[i_y, i_x])`` with x the pair's first threshold."""
    axis = fine_axis(pair)
    values = [float(a) for a in axis]
    j = np.asarray([[objective((a, b)) for a in values] for b in values], dtype=np.float64)
    return axis, j


def robust_point(
    objective: Callable[[Point], float], pair: Pair, best: Point, best_j: float
) -> RobustChoice:
    """The point of J's near-optimal set farthest from its edge.

    Near-optimal: J within ``REL_TOLERANCE`` of the lower of the method's best J and the
    fine grid's minimum (a search that stopped in a shallower basin does not keep it when
    the grid has seen a deeper one). Ties are broken by the distance to the method's best
    point. ``best`` is kept, with a margin of 0, when J is not finite there.
    """
    axis, j = j_surface(objective, pair)
    step = FINE_STEP[pair]
    if not math.isfinite(best_j):
        return RobustChoice(best, best_j, 0.0, (0.0, 0.0), False, j.size)
    reference = min(best_j, float(np.min(j)))
    near = j <= reference + REL_TOLERANCE * abs(reference) + ABS_TOLERANCE
    # Distance to the nearest point outside the set, Ω's border included (the padding).
    padded = np.pad(near, 1, constant_values=False)
    distance = ndimage.distance_transform_edt(padded, sampling=step)[1:-1, 1:-1]
    distance = np.where(near, distance, -1.0)
    rows, cols = np.nonzero(distance >= distance.max() - 1e-9)
    k = int(np.argmin((axis[rows] - best[1]) ** 2 + (axis[cols] - best[0]) ** 2))
    iy, ix = int(rows[k]), int(cols[k])
    point: Point = (float(axis[ix]), float(axis[iy]))
    labels, _ = ndimage.label(near)
    ys, xs = np.nonzero(labels == labels[iy, ix])
    # Width covered by the region's grid cells (one point covers one step).
    extent = (float((xs.max() - xs.min() + 1) * step), float((ys.max() - ys.min() + 1) * step))
    # J changes somewhere between the last grid point inside and the first outside.
    margin = max(0.0, float(distance[iy, ix]) - step / 2)
    moved = abs(point[0] - best[0]) > 1e-9 or abs(point[1] - best[1]) > 1e-9
    return RobustChoice(point, float(j[iy, ix]), margin, extent, moved, j.size)


def _nearest(axis: np.ndarray, value: float) -> int:
    return int(np.argmin(np.abs(axis - value)))
