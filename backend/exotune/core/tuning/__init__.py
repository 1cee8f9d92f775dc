"""Personalization of the transition thresholds (paper section II-E, ARCHITECTURE 2.4-2.5).

* :class:`Objective` — J(TH) of Algorithm 2, event-based.
* :func:`sba_estimate` — statistics-based tuning (eq. 5), with :class:`PopulationStats`
  (``TH_tr`` and ``ICF_tr`` from one :func:`train_on_trials` run, :func:`population_of_trials`).
* :class:`BayesianOptimizer`, :func:`run_bo` — BO in ask/tell form (Algorithm 1),
  resumable from its history.
* :func:`grid_search` — GSA over the grid of Ω.
* :func:`tune` — one entry point for all three, returning a :class:`TuningResult`.
* :func:`tune_pairs` — several pairs in order, chained, returning a :class:`MultiPairResult`.
"""

from .bo import BayesianOptimizer, BoRun, SurrogateGrid, run_bo, surrogate_grid
from .bo_state import BoConfig, BoProgress, BoState, Observation
from .continuation import EARLIER, earlier_points, reevaluated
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
from .population import (
    IcfSummary,
    PopulationStats,
    icf_samples,
    population_of_trials,
    population_stats,
    train_on_trials,
)
from .result import PairNotTunable, TuningError, TuningResult
from .sba import MIN_CYCLES, SbaEstimate, sba_estimate, sba_threshold, subject_summary

__all__ = [
    "ALPHA",
    "C1",
    "C2",
    "EARLIER",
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
    "PairNotTunable",
    "PairProgressCallback",
    "PopulationStats",
    "SbaEstimate",
    "SurrogateGrid",
    "TuningError",
    "VARIANTS",
    "TuningResult",
    "earlier_points",
    "grid_axis",
    "grid_search",
    "icf_samples",
    "objective_value",
    "population_of_trials",
    "population_stats",
    "reevaluated",
    "regularization",
    "run_bo",
    "sba_estimate",
    "sba_threshold",
    "split_trials",
    "subject_summary",
    "surrogate_grid",
    "train_on_trials",
    "tune",
    "tune_pairs",
    "warm_start_points",
]
