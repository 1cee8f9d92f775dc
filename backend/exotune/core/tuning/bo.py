"""Bayesian optimization of one threshold pair (paper Algorithm 1, ARCHITECTURE 2.5).

A scikit-optimize ``Optimizer`` in ask/tell form with a Gaussian-process
surrogate (constant × RBF + white noise, ``normalize_y``) and the paper's
acquisition ``A = k·mean − (1 − k)·std`` with k = 0.5, which is skopt's LCB with
``kappa = (1 − k)/k = 1``. The optimizer's whole state is its history of
observations: :meth:`BayesianOptimizer.from_state` rebuilds it by replaying
``tell``, so a run can be stored after every observation and resumed later.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
from sklearn.base import clone
from skopt import Optimizer
from skopt.learning import GaussianProcessRegressor
from skopt.learning.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel
from skopt.sampler import Halton
from skopt.space import Real

from ..types import Pair
from .bo_state import BoConfig, BoProgress, BoState, Observation, Point, ProgressCallback, as_point
from .result import TuningError


def _make_optimizer(config: BoConfig) -> Optimizer:
    low, high = config.pair.bounds_deg
    kernel = ConstantKernel(1.0, (1e-3, 1e3)) * RBF(
        length_scale=[config.length_scale] * 2, length_scale_bounds=config.length_scale_bounds
    ) + WhiteKernel(config.noise_level, config.noise_level_bounds)
    # noise="gaussian" keeps the white term in the fit but out of the predicted std.
    gp = GaussianProcessRegressor(
        kernel=kernel,
        normalize_y=True,
        noise="gaussian",
        n_restarts_optimizer=2,
        random_state=config.seed,
    )
    return Optimizer(
        dimensions=[Real(low, high), Real(low, high)],
        base_estimator=gp,
        acq_func="LCB",
        acq_func_kwargs={"kappa": config.kappa},
        acq_optimizer=config.acq_optimizer,
        acq_optimizer_kwargs={"n_points": config.acq_points},
        n_initial_points=config.n_initial_points,
        initial_point_generator=Halton(min_skip=1, max_skip=1000),
        random_state=config.seed,
    )


class BayesianOptimizer:
    """Ask/tell BO of one pair whose state is its history.

    ``ask`` first returns the warm-start points in order, then skopt's
    suggestions; it is idempotent until the next ``tell``. ``tell`` accepts the
    asked point or any other point of Ω (recorded as ``"manual"``).

    Notes
    -----
    skopt draws random numbers in ``tell`` (acquisition sampling) and, when a
    suggestion repeats an evaluated point, in ``ask``. So that a rebuilt
    optimizer continues exactly like the uninterrupted one, skopt's ``ask`` is
    called exactly once before every ``tell`` past the warm-start points (and
    never for those), whether or not anyone asked, both live and on replay.
    """

    def __init__(self, config: BoConfig, warm_start: Sequence[tuple[Point, str]] = ()) -> None:
        warm = tuple((as_point(x), s) for x, s in warm_start)
        for x, _ in warm:
            self._check_point(config.pair, x)
        if config.iterations < len(warm):
            raise TuningError(
                f"{config.iterations} iteration(s) cannot even try the {len(warm)} "
                "warm-start points (current thresholds, statistics-based estimate)"
            )
        if config.n_initial_points < len(warm):
            config = replace(config, n_initial_points=len(warm))
        self.config = config
        self.warm_start = warm
        self._opt = _make_optimizer(config)
        self._history: list[Observation] = []
        self._pending: tuple[Point, str] | None = None
        self._skopt_asked = False

    @classmethod
    def from_state(cls, state: BoState) -> BayesianOptimizer:
        """Rebuild an optimizer from stored state by replaying its observations."""
        bo = cls(state.config, state.warm_start)
        for obs in state.history:
            bo._check_point(bo.config.pair, obs.x)
            if not math.isfinite(obs.y):
                raise TuningError(
                    f"stored BO observation {obs.x} has J = {obs.y!r}; J must be a finite number"
                )
            bo._record(obs.x, obs.y, obs.source)
        return bo

    @property
    def history(self) -> tuple[Observation, ...]:
        """Observations so far, in order."""
        return tuple(self._history)

    @property
    def done(self) -> bool:
        """True once ``config.iterations`` observations have been told."""
        return len(self._history) >= self.config.iterations

    @property
    def best(self) -> Observation | None:
        """The observation with the lowest J (the earliest of equal ones)."""
        best: Observation | None = None
        for obs in self._history:
            if best is None or obs.y < best.y:
                best = obs
        return best

    def state(self) -> BoState:
        """Return the serializable state."""
        return BoState(self.config, self.warm_start, tuple(self._history))

    def ask(self) -> tuple[Point, str]:
        """Return the next point to evaluate and its source."""
        if self._pending is None:
            k = len(self._history)
            if k < len(self.warm_start):
                self._pending = self.warm_start[k]
            else:
                source = "initial" if k < self.config.n_initial_points else "model"
                self._pending = (self._skopt_ask(), source)
        return self._pending

    def tell(self, x: Sequence[float], y: float) -> Observation:
        """Record J at ``x``; return the stored observation."""
        point = as_point(x)
        self._check_point(self.config.pair, point)
        if not math.isfinite(y):
            raise TuningError(f"the objective at {point} is not a finite number ({y})")
        pending = self._pending
        source = pending[1] if pending is not None and pending[0] == point else "manual"
        return self._record(point, float(y), source)

    def _record(self, point: Point, y: float, source: str) -> Observation:
        if len(self._history) >= len(self.warm_start) and not self._skopt_asked:
            self._skopt_ask()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # sklearn convergence notes on the kernel bounds
            self._opt.tell([point[0], point[1]], y)
        obs = Observation(point, y, source)
        self._history.append(obs)
        self._pending = None
        self._skopt_asked = False
        return obs

    def _skopt_ask(self) -> Point:
        self._skopt_asked = True
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "evaluated at this point before"
            return as_point(self._opt.ask())

    @staticmethod
    def _check_point(pair: Pair, point: Point) -> None:
        low, high = pair.bounds_deg
        if not all(math.isfinite(v) and low <= v <= high for v in point):
            raise TuningError(
                f"thresholds {point} lie outside the search space [{low:g}, {high:g}] of "
                f"{pair.value}"
            )

    def predict(self, points: Sequence[Point]) -> tuple[np.ndarray, np.ndarray]:
        """Surrogate mean and std of J at ``points``, from a GP fitted on all observations.

        Raises TuningError before the first observation.
        """
        if not self._history:
            raise TuningError("the surrogate needs at least one evaluated point")
        model = clone(self._opt.base_estimator_)
        space = self._opt.space  # skopt's normalized space: the GP works on [0, 1]²
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model.fit(
                space.transform([list(o.x) for o in self._history]), [o.y for o in self._history]
            )
        mean, std = model.predict(space.transform([list(p) for p in points]), return_std=True)
        return np.asarray(mean, dtype=np.float64), np.asarray(std, dtype=np.float64)


@dataclass
class BoRun:
    """Outcome of :func:`run_bo`."""

    optimizer: BayesianOptimizer
    stopped_early: bool = False
    progress: list[BoProgress] = field(default_factory=list)


def run_bo(
    objective: Callable[[Point], float],
    optimizer: BayesianOptimizer,
    *,
    on_iteration: ProgressCallback | None = None,
    should_stop: Callable[[], bool] | None = None,
) -> BoRun:
    """Evaluate asked points until ``iterations`` are done or someone stops the run.

    ``should_stop`` is checked before every evaluation and ``on_iteration`` is
    called after it; ``on_iteration`` returning False (not None) stops the run.
    Stopping keeps every observation made so far, so the best so far is returned.
    """
    run = BoRun(optimizer)
    total = optimizer.config.iterations
    while not optimizer.done:
        if should_stop is not None and should_stop():
            run.stopped_early = True
            break
        x, _ = optimizer.ask()
        obs = optimizer.tell(x, objective(x))
        best = optimizer.best
        assert best is not None
        progress = BoProgress(
            len(optimizer.history), total, obs.x, obs.y, best.y, best.x, obs.source
        )
        run.progress.append(progress)
        if on_iteration is not None and on_iteration(progress) is False:
            run.stopped_early = not optimizer.done
            break
    return run


class SurrogateGrid(NamedTuple):
    """Surrogate over a grid of the pair's space; 2-D arrays are indexed ``[i_y, i_x]``."""

    grid_x: np.ndarray
    grid_y: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    acquisition: np.ndarray


def surrogate_grid(state: BoState | BayesianOptimizer, n: int = 50) -> SurrogateGrid:
    """Surrogate mean, std and LCB acquisition on an ``n × n`` grid of Ω, for plotting.

    ``grid_x`` holds the first threshold of the pair (walk → other), ``grid_y`` the second.
    """
    bo = state if isinstance(state, BayesianOptimizer) else BayesianOptimizer.from_state(state)
    low, high = bo.config.pair.bounds_deg
    axis = np.linspace(low, high, n)
    gx, gy = np.meshgrid(axis, axis)
    mean, std = bo.predict(list(zip(gx.ravel().tolist(), gy.ravel().tolist(), strict=True)))
    mean, std = mean.reshape(n, n), std.reshape(n, n)
    return SurrogateGrid(axis, axis.copy(), mean, std, mean - bo.config.kappa * std)
