"""Personalization of the transition thresholds (paper section II-E, ARCHITECTURE 2.4-2.5).

* :class:`Objective` — J(TH) of Algorithm 2, event-based.
* :func:`sba_estimate` — statistics-based tuning (eq. 5).
* :class:`BayesianOptimizer`, :func:`run_bo` — BO in ask/tell form (Algorithm 1),
  resumable from its history.
* :func:`grid_search` — GSA over the grid of Ω.
* :func:`tune` — one entry point for all three, returning a :class:`TuningResult`.
* :func:`tune_pairs` — several pairs in order, chained, returning a :class:`MultiPairResult`.
"""

from .bo import BayesianOptimizer, BoRun, SurrogateGrid, run_bo, surrogate_grid
from .bo_state import BoConfig, BoProgress, BoState, Observation
from .engine import METHODS, N_TRAIN_TRANSITIONS, split_trials, tune, warm_start_points
from .grid import GRID_STEP, GridResult, grid_axis, grid_search
from .objective import (
    ALPHA,
    C1,
    C2,
    REGULARIZATION,
    VARIANTS,
    Objective,
    objective_value,
    regularization,
)
from .pairs import MultiPairResult, PairProgressCallback, tune_pairs
from .result import TuningError, TuningResult
from .sba import (
    MIN_CYCLES,
    IcfSummary,
    PopulationStats,
    SbaEstimate,
    population_stats,
    sba_estimate,
    sba_threshold,
)

__all__ = [
    "ALPHA",
    "C1",
    "C2",
    "GRID_STEP",
    "METHODS",
    "MIN_CYCLES",
    "N_TRAIN_TRANSITIONS",
    "REGULARIZATION",
    "BayesianOptimizer",
    "BoConfig",
    "BoProgress",
    "BoRun",
    "BoState",
    "GridResult",
    "IcfSummary",
    "MultiPairResult",
    "Objective",
    "Observation",
    "PairProgressCallback",
    "PopulationStats",
    "SbaEstimate",
    "SurrogateGrid",
    "TuningError",
    "VARIANTS",
    "TuningResult",
    "grid_axis",
    "grid_search",
    "objective_value",
    "population_stats",
    "regularization",
    "run_bo",
    "sba_estimate",
    "sba_threshold",
    "split_trials",
    "surrogate_grid",
    "tune",
    "tune_pairs",
    "warm_start_points",
]
