"""Human-in-the-loop BO: the device runs the asked thresholds, a labelled trial measures J.

The optimizer can be stored after every observation (``to_dict``) and rebuilt
days later (``from_dict``), because its state is its history.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from ..pipeline import ProcessedTrial, process_trial
from ..trial import Trial
from ..types import Pair, ThresholdSet
from .bo import BayesianOptimizer
from .bo_state import BoConfig, BoProgress, BoState, Point
from .engine import warm_start_points
from .objective import objective_value
from .result import TuningError
from .sba import PopulationStats

_KIND = "exotune.tuning.human_in_the_loop"


class HumanInTheLoop:
    """Tune one pair across live trials.

    ``ask`` gives the full threshold set to load on the device for the next
    trial; after the trial, ``tell`` (or ``tell_trial`` with the labelled trial)
    records its J. The first asks are the current thresholds and, when the
    labelled trials given to :meth:`start` allow it, the SBA estimate.
    """

    def __init__(self, base: ThresholdSet, optimizer: BayesianOptimizer) -> None:
        _check_base(base)
        self.base = base
        self.optimizer = optimizer
        self.pair = optimizer.config.pair
        self.notes: list[str] = []

    @classmethod
    def start(
        cls,
        base: ThresholdSet,
        pair: Pair | str,
        *,
        trials: Sequence[Trial | ProcessedTrial] = (),
        population: PopulationStats | None = None,
        iterations: int = 30,
        n_initial_points: int = 5,
        seed: int = 0,
    ) -> HumanInTheLoop:
        """Begin a session; labelled ``trials`` (if any) feed the SBA warm start."""
        pair = pair if isinstance(pair, Pair) else Pair.parse(pair)
        _check_base(base)
        processed = [t if isinstance(t, ProcessedTrial) else process_trial(t, base) for t in trials]
        notes: list[str] = []
        if processed:
            warm = warm_start_points(processed, pair, base, population, notes)
        else:
            go, back = pair.transitions
            warm = [((base[go], base[back]), "current")]
            notes.append("statistics-based warm start skipped: no labelled trial given")
        config = BoConfig(pair, iterations=iterations, n_initial_points=n_initial_points, seed=seed)
        session = cls(base, BayesianOptimizer(config, warm))
        session.notes = notes
        return session

    @property
    def done(self) -> bool:
        """True once all iterations have been measured."""
        return self.optimizer.done

    def ask(self) -> ThresholdSet:
        """The threshold set to try on the device next (the same until ``tell``)."""
        x, _ = self.optimizer.ask()
        return self._thresholds(x)

    def tell(self, thresholds: ThresholdSet | Sequence[float], j_measured: float) -> BoProgress:
        """Record the J measured with ``thresholds`` (a full set or the pair's two values)."""
        point = self._point_of(thresholds)
        obs = self.optimizer.tell(point, float(j_measured))
        best = self.optimizer.best
        assert best is not None
        return BoProgress(
            len(self.optimizer.history),
            self.optimizer.config.iterations,
            obs.x,
            obs.y,
            best.y,
            best.x,
            obs.source,
        )

    def tell_trial(
        self,
        trial: Trial | ProcessedTrial | Sequence[Trial | ProcessedTrial],
        thresholds: ThresholdSet,
    ) -> BoProgress:
        """Measure J on the labelled trial(s) recorded with ``thresholds`` and record it."""
        items = [trial] if isinstance(trial, Trial | ProcessedTrial) else list(trial)
        processed = [
            t if isinstance(t, ProcessedTrial) else process_trial(t, thresholds) for t in items
        ]
        self._point_of(thresholds)
        return self.tell(thresholds, objective_value(processed, self.pair, thresholds))

    @property
    def best_thresholds(self) -> ThresholdSet | None:
        """The best set measured so far (None before the first ``tell``)."""
        best = self.optimizer.best
        return None if best is None else self._thresholds(best.x)

    @property
    def best_j(self) -> float | None:
        """J of the best set measured so far."""
        best = self.optimizer.best
        return None if best is None else best.y

    def to_dict(self) -> dict[str, Any]:
        """Serializable session: base thresholds, optimizer state, notes."""
        return {
            "kind": _KIND,
            "base": self.base.to_dict(),
            "state": self.optimizer.state().to_dict(),
            "notes": list(self.notes),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> HumanInTheLoop:
        """Rebuild a session stored with ``to_dict`` (replays every observation)."""
        if not isinstance(data, Mapping) or data.get("kind") != _KIND:
            raise TuningError("this is not a stored human-in-the-loop tuning session")
        try:
            base = ThresholdSet.from_dict(data["base"])
        except (KeyError, TypeError, ValueError) as exc:
            raise TuningError(f"stored session has no valid base thresholds: {exc}") from None
        state = BoState.from_dict(data.get("state", {}))
        session = cls(base, BayesianOptimizer.from_state(state))
        session.notes = [str(n) for n in data.get("notes", [])]
        return session

    def _thresholds(self, x: Point) -> ThresholdSet:
        go, back = self.pair.transitions
        return self.base.with_values({go: x[0], back: x[1]})

    def _point_of(self, thresholds: ThresholdSet | Sequence[float]) -> Point:
        go, back = self.pair.transitions
        if isinstance(thresholds, ThresholdSet):
            others_base = [v for t, v in self.base.as_dict().items() if t not in (go, back)]
            others = [v for t, v in thresholds.as_dict().items() if t not in (go, back)]
            if others != others_base or thresholds.exo_model != self.base.exo_model:
                raise TuningError(
                    f"these thresholds differ from the session's outside {self.pair.value}; "
                    "J measured with them says nothing about this pair alone"
                )
            return (thresholds[go], thresholds[back])
        values = list(thresholds)
        if len(values) != 2:
            raise TuningError(f"give the two thresholds of {self.pair.value}, got {values}")
        return (float(values[0]), float(values[1]))


def _check_base(base: ThresholdSet) -> None:
    problems = base.out_of_bounds()
    if problems:
        raise TuningError(
            "the current thresholds lie outside the search space: " + "; ".join(problems)
        )
