"""Bayesian optimization: reproducibility, warm start, stopping, resume."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from exotune.core.pipeline import ProcessedTrial, icf_observations, process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.tuning import (
    BayesianOptimizer,
    BoConfig,
    BoProgress,
    BoState,
    IcfSummary,
    Objective,
    PopulationStats,
    TuningError,
    run_bo,
    sba_estimate,
    surrogate_grid,
    tune,
)
from exotune.core.types import Pair, ThresholdSet, Transition

BASE = ThresholdSet.default("ewalk")
PAIR = Pair.STAIR_DESCENT
CURRENT = (BASE[Transition.W_SD], BASE[Transition.SD_W])


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread() -> Iterator[None]:
    """GP fits on at most 30 points gain nothing from BLAS threads and lose a lot on busy cores."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def bowl(x: tuple[float, float]) -> float:
    """A cheap stand-in objective with its minimum at (6, 4)."""
    return (x[0] - 6.0) ** 2 / 100 + (x[1] - 4.0) ** 2 / 50


def config(**kw: object) -> BoConfig:
    settings: dict[str, object] = {"iterations": 12, "acq_points": 500, "seed": 3} | kw
    return BoConfig(PAIR, **settings)  # type: ignore[arg-type]


def run(
    cfg: BoConfig, warm: list[tuple[tuple[float, float], str]] | None = None
) -> BayesianOptimizer:
    bo = BayesianOptimizer(cfg, warm if warm is not None else [(CURRENT, "current")])
    run_bo(bowl, bo)
    return bo


def test_same_seed_same_trace_other_seed_other_trace() -> None:
    a, b, c = run(config()), run(config()), run(config(seed=4))
    assert a.history == b.history
    assert [o.x for o in a.history] != [o.x for o in c.history]
    assert len(a.history) == 12
    assert [o.source for o in a.history][:5] == ["current"] + ["initial"] * 4
    assert {o.source for o in a.history[5:]} == {"model"}
    assert a.best is not None
    assert a.best.y == min(o.y for o in a.history)


def test_warm_start_points_are_the_first_two_evaluations() -> None:
    sba = (7.5, 3.0)
    bo = run(config(), [(CURRENT, "current"), (sba, "sba")])
    assert bo.history[0].x == CURRENT
    assert bo.history[0].source == "current"
    assert bo.history[1].x == sba
    assert bo.history[1].source == "sba"


def test_callback_can_stop_early_and_the_best_so_far_is_kept() -> None:
    seen: list[BoProgress] = []

    def on_iteration(p: BoProgress) -> bool | None:
        seen.append(p)
        return False if p.iteration == 7 else None

    bo = BayesianOptimizer(config(), [(CURRENT, "current")])
    outcome = run_bo(bowl, bo, on_iteration=on_iteration)
    assert outcome.stopped_early
    assert len(bo.history) == 7 == len(seen)
    assert seen[-1].total == 12
    assert seen[-1].best_j == min(o.y for o in bo.history)
    assert bo.best is not None
    assert seen[-1].best_thresholds == bo.best.x
    assert [p.thresholds_tried for p in seen] == [o.x for o in bo.history]

    stopped = run_bo(bowl, BayesianOptimizer(config()), should_stop=lambda: True)
    assert stopped.stopped_early
    assert stopped.optimizer.history == ()


def test_resume_from_history_continues_like_the_uninterrupted_run() -> None:
    full = run(config(iterations=14))
    partial = BayesianOptimizer(config(iterations=14), [(CURRENT, "current")])
    for _ in range(8):
        x, _source = partial.ask()
        partial.tell(x, bowl(x))
    stored = json.loads(json.dumps(partial.state().to_dict()))
    resumed = BayesianOptimizer.from_state(BoState.from_dict(stored))
    assert resumed.history == partial.history
    assert resumed.ask() == (full.history[8].x, full.history[8].source)
    run_bo(bowl, resumed)
    assert resumed.history == full.history


def test_ask_is_idempotent_until_tell_and_manual_points_are_accepted() -> None:
    bo = BayesianOptimizer(config(), [(CURRENT, "current")])
    assert bo.ask() == bo.ask() == (CURRENT, "current")
    bo.tell(CURRENT, 1.0)
    first = bo.ask()
    assert bo.ask() == first
    obs = bo.tell((3.0, 3.0), 0.5)
    assert obs.source == "manual"
    assert bo.best is not None
    assert bo.best.x == (3.0, 3.0)


def test_bad_input_is_refused() -> None:
    with pytest.raises(TuningError, match="cannot even try the 2 warm-start points"):
        BayesianOptimizer(config(iterations=1), [(CURRENT, "current"), ((1.0, 1.0), "sba")])
    bo = BayesianOptimizer(config())
    with pytest.raises(TuningError, match="outside the search space"):
        bo.tell((30.0, 5.0), 1.0)
    with pytest.raises(TuningError, match="not a finite number"):
        bo.tell((3.0, 5.0), math.nan)
    with pytest.raises(TuningError, match="iterations must be at least 1"):
        BoConfig(PAIR, iterations=0)
    with pytest.raises(TuningError, match="malformed"):
        BoState.from_dict({"history": []})


def test_surrogate_grid_for_plotting() -> None:
    bo = run(config(iterations=8))
    grid = surrogate_grid(bo.state(), n=20)
    gx, gy, mean, std, acquisition = grid
    assert gx[0] == 0.0
    assert gx[-1] == 25.0
    assert len(gy) == 20
    assert mean.shape == std.shape == acquisition.shape == (20, 20)
    assert np.all(std >= 0)
    assert np.all(np.isfinite(mean))
    assert np.allclose(acquisition, mean - 1.0 * std)
    # The fitted mean is lowest near the bowl's minimum (6, 4) rather than far from it.
    i_y, i_x = np.unravel_index(np.argmin(mean), mean.shape)
    assert abs(gx[i_x] - 6.0) < 8
    assert abs(gy[i_y] - 4.0) < 8
    with pytest.raises(TuningError, match="at least one evaluated point"):
        surrogate_grid(BayesianOptimizer(config()))


@pytest.fixture(scope="module")
def outlier() -> list[ProcessedTrial]:
    """A simulated small-step-descent subject: default W-SD/SD-W thresholds miss its stairs."""
    cohort = simulate_cohort(4, seed=1, exo_model="ewalk", profile="outlier")
    for _subject, trials in cohort:
        if trials[0].trial.metadata.get("outlier_kind") == "small_step_descent":
            return [process_trial(s.trial, BASE) for s in trials]
    raise AssertionError("the seeded cohort holds a small_step_descent subject")


def test_bo_on_an_outlier_nears_the_grid_minimum_and_improves_accuracy(
    outlier: list[ProcessedTrial],
) -> None:
    gsa = tune("gsa", PAIR, outlier, BASE)
    go, back = PAIR.transitions
    before = gsa.before.counts()
    assert before[go].total == 3
    assert before[go].correct + before[back].correct == 0
    # J is piecewise constant and its best region is a few degrees wide, so a single
    # 30-evaluation run can stop just short of it (acceptance: ≥ 80 % of subjects);
    # two of three seeds must reach it.
    reached = 0
    for seed in (0, 1, 2):
        bo = tune("bo", PAIR, outlier, BASE, seed=seed)
        assert bo.evaluations == 30
        assert bo.trace[0]["source"] == "current"
        after = bo.after.counts()
        improved = after[go].correct + after[back].correct > 0
        reached += bo.best_j <= 1.05 * gsa.best_j and improved
        # The reported J is the objective's value at the chosen thresholds.
        objective = Objective(outlier[:2], PAIR, BASE, variant=bo.objective)
        assert objective(bo.pair_values) == pytest.approx(bo.best_j, abs=1e-12)
    assert reached >= 2


def test_tune_warm_starts_with_current_then_sba_and_can_be_stopped(
    outlier: list[ProcessedTrial],
) -> None:
    train = outlier[:2]
    stats = {}
    for t in PAIR.transitions:
        own = IcfSummary.of(icf_observations(train, t).positives)
        stats[t] = IcfSummary(1.1 * own.mean, own.std, own.n)  # a population 10 % above
    population = PopulationStats("ewalk", stats, "test", thresholds=BASE.as_dict())
    estimate = sba_estimate(train, PAIR, population, margin=False)  # BO warms with eq. 5

    def stop_after_three(p: BoProgress) -> bool:
        return p.iteration < 3

    result = tune("bo", PAIR, outlier, BASE, population=population, on_iteration=stop_after_three)
    assert [row["source"] for row in result.trace] == ["current", "sba", "initial"]
    assert tuple(result.trace[0]["thresholds"]) == CURRENT
    assert tuple(result.trace[1]["thresholds"]) == estimate.values
    assert result.evaluations == 3
    assert "stopped after 3 of 30 iterations" in result.notes
    best = min(result.trace, key=lambda row: row["j"])
    # Three points leave J's minimum unexplored: the proposal is the centre of the
    # near-optimal region the fine grid finds (robust.py), never worse than the best seen.
    assert result.best_j <= best["j"]
    assert any("chose its centre" in note for note in result.notes)
    objective = Objective(train, PAIR, BASE, variant="strict")
    assert objective(result.pair_values) == pytest.approx(result.best_j)


def test_tune_notes_why_the_sba_warm_start_was_skipped(outlier: list[ProcessedTrial]) -> None:
    empty = PopulationStats("ewalk", {}, "none")
    result = tune("bo", PAIR, outlier, BASE, population=empty, iterations=2)
    assert [row["source"] for row in result.trace] == ["current", "initial"]
    assert any("warm start skipped: W-SD: no population ICF statistics" in n for n in result.notes)


def test_bo_uses_the_papers_surrogate_and_acquisition() -> None:
    """GP with an RBF kernel plus white noise, normalized y, LCB with kappa = 1 (k = 0.5)."""
    from sklearn.gaussian_process.kernels import RBF, WhiteKernel

    from exotune.core.tuning import BayesianOptimizer, BoConfig

    bo = BayesianOptimizer(BoConfig(PAIR))
    opt = bo._opt  # the skopt Optimizer in ask/tell form
    assert opt.acq_func == "LCB"
    assert opt.acq_func_kwargs["kappa"] == 1.0
    gp = opt.base_estimator_
    assert gp.normalize_y is True
    parts = [gp.kernel.k1.k2, gp.kernel.k2]
    assert isinstance(parts[0], RBF)
    assert isinstance(parts[1], WhiteKernel)
    assert BoConfig(PAIR).iterations == 30


def test_tune_resumes_an_interrupted_bo_run_from_its_history(
    outlier: list[ProcessedTrial],
) -> None:
    from exotune.core.tuning import Observation

    whole = tune("bo", PAIR, outlier, BASE, iterations=12, seed=3)
    calls = {"n": 0}

    def stop_after_five() -> bool:
        calls["n"] += 1
        return calls["n"] > 5

    part = tune("bo", PAIR, outlier, BASE, iterations=12, seed=3, should_stop=stop_after_five)
    assert part.evaluations == 5
    history = [Observation(tuple(r["thresholds"]), r["j"], r["source"]) for r in part.trace]
    seen: list[int] = []
    resumed = tune(
        "bo",
        PAIR,
        outlier,
        BASE,
        iterations=12,
        seed=3,
        history=history,
        on_iteration=lambda p: seen.append(p.iteration),
    )
    assert seen == list(range(6, 13))  # only the new evaluations are reported
    assert [r["thresholds"] for r in resumed.trace] == [r["thresholds"] for r in whole.trace]
    assert resumed.best_j == whole.best_j
    assert resumed.thresholds == whole.thresholds
    with pytest.raises(TuningError, match="only a Bayesian-optimization run"):
        tune("gsa", PAIR, outlier, BASE, history=history)
