"""Continue a BO search on a grown data set: the earlier points, re-evaluated, are its history.

A personalization run (docs/personalization.md) tunes again each time a labelled trial
arrives. Its search does not start over: the points the previous step evaluated, and the
candidate it proposed, are evaluated again with the objective of the grown training set
(J of a point changes when trials are added), and the optimizer is rebuilt from those
observations (:meth:`~.bo.BayesianOptimizer.from_state`) and asked for the new points. With
at least ``n_initial_points`` earlier points no initial (Halton) point is drawn again: the
surrogate proposes from the first new evaluation on.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from .bo_state import BoProgress, Observation, Point, ProgressCallback, as_point

#: The source of an observation that re-evaluates an earlier step's point on the grown data.
EARLIER = "earlier"


def earlier_points(previous: Sequence[Sequence[float]], candidate: Point | None) -> list[Point]:
    """The points a continued search starts from, in order.

    The previous step's evaluated points as they came, then the run's candidate for the
    pair when it is not among them (the candidate is the searched point moved to the
    centre of its plateau, or the best harmless one: often a point the search never asked).
    """
    points = [as_point(x) for x in previous]
    if candidate is not None and as_point(candidate) not in points:
        points.append(as_point(candidate))
    return points


def reevaluated(
    objective: Callable[[Point], float],
    earlier: Sequence[Point],
    history: Sequence[Observation],
    *,
    total: int,
    on_iteration: ProgressCallback | None = None,
) -> list[Observation]:
    """The history to rebuild the optimizer from: ``earlier`` re-evaluated, then ``history``.

    ``history`` is what this search stored already (an interrupted step resuming): its
    leading ``"earlier"`` observations stand for the first earlier points, which are not
    evaluated again; the rest of ``earlier`` is, when ``history`` holds nothing else yet.
    ``on_iteration`` is called after each re-evaluation (source ``"earlier"``) so that a
    caller stores them like any other evaluation; ``total`` is the search's iteration count.
    """
    done = 0
    while done < len(history) and history[done].source == EARLIER:
        done += 1
    out = list(history)
    if done < len(history) or done >= len(earlier):
        return out  # the new evaluations started: every earlier point was stored before
    best: Observation | None = min(out, key=lambda o: o.y) if out else None
    for x in earlier[done:]:
        obs = Observation(as_point(x), float(objective(x)), EARLIER)
        out.append(obs)
        if best is None or obs.y < best.y:
            best = obs
        if on_iteration is not None:
            on_iteration(BoProgress(len(out), total, obs.x, obs.y, best.y, best.x, EARLIER))
    return out
