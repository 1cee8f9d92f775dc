"""One entry point for the three tuning methods: input checks, train/eval split, accuracy."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ..accuracy import AccuracyReport
from ..pipeline import ProcessedTrial, evaluate, process_trial
from ..trial import Trial, gt_transitions
from ..types import MODE_CODES, Pair, ThresholdSet
from .bo import BayesianOptimizer, run_bo
from .bo_state import BoConfig, BoState, Observation, Point, ProgressCallback
from .grid import grid_search
from .objective import VARIANTS, Objective
from .population import PopulationStats, population_stats
from .result import PairNotTunable, TuningError, TuningResult, trace_row
from .sba import sba_estimate

METHODS = ("sba", "bo", "gsa")
#: Default split: train on the trials holding the first this-many walk → class1 transitions.
N_TRAIN_TRANSITIONS = 2
TrialLike = Trial | ProcessedTrial


def _name(p: ProcessedTrial) -> str:
    return p.trial.name or "a trial"


def _require_labelled(trials: Sequence[ProcessedTrial], role: str) -> None:
    for p in trials:
        if not p.trial.is_labelled:
            raise TuningError(
                f"{role} trial {_name(p)} has no ground-truth labels; tuning needs trials "
                "annotated with the locomotion mode"
            )


def split_trials(
    trials: Sequence[ProcessedTrial], pair: Pair, n_transitions: int = N_TRAIN_TRANSITIONS
) -> tuple[list[ProcessedTrial], list[ProcessedTrial], list[str]]:
    """Default train/eval split of a subject's trials, in the order given.

    Training: the trials that contain the subject's first ``n_transitions``
    ground-truth transitions walk → class1 of the pair (with the protocol's one
    transition per trial, the first two trials). Evaluation: all other trials.
    Returns ``(train, eval, notes)``; with fewer transitions than asked for, all
    that exist are used and a note says so.
    """
    go = pair.transitions[0]
    train: list[ProcessedTrial] = []
    evaluation: list[ProcessedTrial] = []
    found = 0
    for p in trials:
        mode = p.trial.mode
        count = 0
        if mode is not None:
            count = sum(g.transition is go for g in gt_transitions(mode, p.trial.time_s))
        if found < n_transitions and count:
            train.append(p)
            found += count
        else:
            evaluation.append(p)
    notes = []
    if found == 0:
        raise PairNotTunable(
            f"none of the trials contains a {go.value} ground-truth transition, so there is "
            f"nothing to tune {pair.value} on"
        )
    if found < n_transitions:
        notes.append(
            f"only {found} {go.value} transition(s) found; all of them are used for training"
        )
    if not evaluation:
        notes.append("no trial is left for evaluation; accuracy before/after is empty")
    return train, evaluation, notes


def tune(
    method: str,
    pair: Pair | str,
    trials: Sequence[TrialLike],
    base_thresholds: ThresholdSet,
    *,
    train: Sequence[TrialLike] | None = None,
    eval: Sequence[TrialLike] | None = None,  # shadows the builtin: the name callers use
    iterations: int = 30,
    seed: int = 0,
    on_iteration: ProgressCallback | None = None,
    should_stop: Callable[[], bool] | None = None,
    population: PopulationStats | None = None,
    n_initial_points: int = 5,
    objective: str = "guarded",
    history: Sequence[Observation] = (),
) -> TuningResult:
    """Tune one threshold pair of one subject with SBA, BO or GSA.

    Parameters
    ----------
    method
        ``"sba"``, ``"bo"`` or ``"gsa"``.
    pair
        The pair to tune (``Pair`` or a spelling ``Pair.parse`` accepts).
    trials
        The subject's labelled trials in protocol order (raw trials are processed
        with the band and detector settings of ``base_thresholds``).
    base_thresholds
        The current six thresholds; all must lie in Ω.
    train, eval
        Explicit training / evaluation trials. Given only one, the other is the
        rest of ``trials``; given neither, :func:`split_trials` decides.
    iterations, seed, n_initial_points
        BO settings (:class:`~.bo.BoConfig`); ignored by SBA and GSA.
    on_iteration, should_stop
        Progress callback and stop request (BO and GSA), see :func:`~.bo.run_bo`.
    population
        ICF statistics for SBA (method and BO warm start); default: the packaged
        statistics of ``base_thresholds.exo_model``.
    objective
        ``"guarded"`` (default) or ``"paper"``: the variant of J that BO and GSA
        minimize (see :mod:`exotune.core.tuning.objective`).
    history
        BO only: observations of an interrupted run of the same job (same trials,
        thresholds, settings and seed). The optimizer is rebuilt by replaying them
        (``BayesianOptimizer.from_state``) and the run continues where it stopped;
        ``on_iteration`` is called for the new evaluations only.

    Raises
    ------
    TuningError
        Unknown method or pair, thresholds outside Ω, unlabelled trials, an empty
        training set, training trials without the pair's transitions, too few
        iterations for the warm start, or an SBA estimate that cannot be made.
    """
    if objective not in VARIANTS:
        raise TuningError(f"unknown objective {objective!r}; use one of {list(VARIANTS)}")
    method = method.strip().lower()
    if history and method != "bo":
        raise TuningError("only a Bayesian-optimization run can be resumed from its history")
    if method not in METHODS:
        raise TuningError(f"unknown tuning method {method!r}; use one of {list(METHODS)}")
    try:
        pair = pair if isinstance(pair, Pair) else Pair.parse(pair)
    except ValueError as exc:
        raise TuningError(str(exc)) from None
    problems = base_thresholds.out_of_bounds()
    if problems:
        raise TuningError(
            "the current thresholds lie outside the search space: " + "; ".join(problems)
        )
    train_set, eval_set, notes = _select_trials(trials, train, eval, pair, base_thresholds)

    start = time.perf_counter()
    objective_fn = Objective(train_set, pair, base_thresholds, variant=objective)
    go, back = pair.transitions
    current: Point = (base_thresholds[go], base_thresholds[back])
    trace: list[dict[str, Any]] = []
    if method == "sba":
        stats = population or population_stats(base_thresholds.exo_model)
        estimate = sba_estimate(train_set, pair, stats)
        best, notes = estimate.values, [*notes, *estimate.notes]
        evaluations, best_j = 0, objective_fn(best)  # J reported, not searched
    elif method == "gsa":
        grid = grid_search(
            objective_fn, pair, current, on_iteration=on_iteration, should_stop=should_stop
        )
        best, best_j, evaluations, trace = grid.best, grid.best_j, grid.evaluations, grid.trace
    else:
        warm = warm_start_points(train_set, pair, base_thresholds, population, notes)
        config = BoConfig(pair, iterations=iterations, n_initial_points=n_initial_points, seed=seed)
        optimizer = (
            BayesianOptimizer.from_state(BoState(config, tuple(warm), tuple(history)))
            if history
            else BayesianOptimizer(config, warm)
        )
        if history:
            notes.append(f"resumed after {len(history)} stored evaluation(s)")
        run = run_bo(
            objective_fn,
            optimizer,
            on_iteration=on_iteration,
            should_stop=should_stop,
        )
        best_obs = run.optimizer.best
        best, best_j = (best_obs.x, best_obs.y) if best_obs else (current, math.nan)
        trace = _bo_trace(run.optimizer.history)
        evaluations = len(trace)
        if run.stopped_early:
            notes.append(f"stopped after {evaluations} of {iterations} iterations")
    best, best_j = _do_no_harm(
        train_set, pair, base_thresholds, best, best_j, trace, notes, objective_fn
    )
    seconds = time.perf_counter() - start

    tuned = base_thresholds.with_values({go: best[0], back: best[1]})
    return TuningResult(
        method=method,
        pair=pair,
        thresholds=tuned,
        before=evaluate(eval_set, base_thresholds),
        after=evaluate(eval_set, tuned),
        evaluations=evaluations,
        seconds=seconds,
        best_j=best_j,
        trace=trace,
        notes=notes,
        objective=objective,
    )


def _harm(
    train: Sequence[ProcessedTrial], pair: Pair, a: AccuracyReport, after: ThresholdSet
) -> str:
    """Why ``after`` is worse than the baseline report ``a`` on the training trials ('' if not).

    Worse means: a transition of any type detected before is missed now, or the FSM makes
    more than one extra false switch per trial *outside* the pair's own mode (a pair that
    makes the FSM flicker into stair descent during level walking loses other transitions
    on new trials; flicker inside the pair's own mode is what J itself already weighs).
    """
    b = evaluate(train, after)
    ca, cb = a.counts(), b.counts()
    lost = sum(max(0, ca[t].correct - cb[t].correct) for t in ca)
    if lost:
        return f"would lose {lost} detection(s) of other transitions"
    own = MODE_CODES[pair.transitions[0].target]

    def outside(report: AccuracyReport) -> int:
        count = 0
        for p, acc in zip(train, report.trials, strict=True):
            mode, time_s = p.trial.mode, p.trial.time_s
            assert mode is not None
            for f in acc.false_switches:
                k = min(int(np.searchsorted(time_s, f.time_s)), len(mode) - 1)
                count += int(mode[k] != own)
        return count

    extra = outside(b) - outside(a)
    if extra > len(train):
        return f"would add {extra} false FSM switches outside {pair.transitions[0].target.value}"
    return ""


def _do_no_harm(
    train: Sequence[ProcessedTrial],
    pair: Pair,
    base: ThresholdSet,
    best: Point,
    best_j: float,
    trace: Sequence[dict[str, Any]],
    notes: list[str],
    objective_fn: Objective,
) -> tuple[Point, float]:
    """Never propose a pair that does worse than the current one on the training trials.

    J weighs samples, not detections: its minimum can trade a detection of another
    transition for many cheaper samples (e.g. an FSM that flickers into stair descent
    during level walking). A clinician should never be offered a set that loses what the
    current one finds, so the best-J point that does no harm is chosen instead, or the
    current thresholds are kept.
    """
    go, back = pair.transitions
    baseline = evaluate(train, base)

    def harm(point: Point) -> str:
        return _harm(train, pair, baseline, base.with_values({go: point[0], back: point[1]}))

    why = harm(best)
    if not why:
        return best, best_j
    for row in sorted(trace, key=lambda r: r["j"]):
        point = (float(row["thresholds"][0]), float(row["thresholds"][1]))
        if not harm(point):
            notes.append(
                f"the lowest-J thresholds {best[0]:.4g}, {best[1]:.4g} {why} on the training "
                f"trials; chose {point[0]:.4g}, {point[1]:.4g} (J {row['j']:.4g}), the best "
                "that does no harm"
            )
            return point, float(row["j"])
    current = (base[go], base[back])
    notes.append(
        f"every evaluated threshold pair does harm on the training trials (the best {why}); "
        "the current thresholds are kept"
    )
    return current, float(objective_fn(current))


def _processor(base: ThresholdSet) -> Callable[[Sequence[TrialLike]], list[ProcessedTrial]]:
    """Process each trial once (by identity), so the same object is one trial everywhere."""
    cache: dict[int, ProcessedTrial] = {}

    def processed(items: Sequence[TrialLike]) -> list[ProcessedTrial]:
        for item in items:
            if id(item) in cache:
                continue
            if isinstance(item, ProcessedTrial):
                cache[id(item)] = item
            else:
                cache[id(item)] = process_trial(item, base)
        return [cache[id(item)] for item in items]

    return processed


def _select_trials(
    trials: Sequence[TrialLike],
    train: Sequence[TrialLike] | None,
    evaluation: Sequence[TrialLike] | None,
    pair: Pair,
    base: ThresholdSet,
) -> tuple[list[ProcessedTrial], list[ProcessedTrial], list[str]]:
    """Process the trials once each and decide the training and evaluation sets."""
    processed = _processor(base)
    pool = processed(trials)
    notes: list[str] = []
    if train is None and evaluation is None:
        _require_labelled(pool, "the")
        train_set, eval_set, notes = split_trials(pool, pair)
    else:
        train_set = processed(train) if train is not None else []
        eval_set = processed(evaluation) if evaluation is not None else []
        chosen = {id(p) for p in train_set + eval_set}
        rest = [p for p in pool if id(p) not in chosen]
        if train is None:
            train_set = rest
        elif evaluation is None:
            eval_set = rest
    eval_ids = {id(p) for p in eval_set}
    in_both = [p.trial.name or "(unnamed trial)" for p in train_set if id(p) in eval_ids]
    if in_both:
        names = ", ".join(in_both)
        raise TuningError(
            f"a trial cannot be both a training and an evaluation trial: {names}; "
            "evaluating on training data would overstate the accuracy"
        )
    if not train_set:
        raise TuningError("the training set is empty; give at least one labelled trial to tune on")
    _require_labelled(train_set, "training")
    _require_labelled(eval_set, "evaluation")
    _require_pair_transitions(train_set, pair)
    return train_set, eval_set, notes


def _bo_trace(history: Sequence[Observation]) -> list[dict[str, Any]]:
    trace = []
    running = math.inf
    for k, obs in enumerate(history, start=1):
        running = min(running, obs.y)
        trace.append(trace_row(k, obs.x, obs.y, running, obs.source))
    return trace


def warm_start_points(
    train: Sequence[ProcessedTrial],
    pair: Pair,
    base: ThresholdSet,
    population: PopulationStats | None,
    notes: list[str],
) -> list[tuple[Point, str]]:
    """BO's first points: the current thresholds, then the SBA estimate when it can be made.

    Why SBA was skipped is appended to ``notes``.
    """
    go, back = pair.transitions
    current: Point = (base[go], base[back])
    warm: list[tuple[Point, str]] = [(current, "current")]
    try:
        stats = population or population_stats(base.exo_model)
        estimate = sba_estimate(train, pair, stats).values
    except TuningError as exc:
        notes.append(f"statistics-based warm start skipped: {exc}")
        return warm
    if estimate == current:
        notes.append("statistics-based warm start skipped: it equals the current thresholds")
    else:
        warm.append((estimate, "sba"))
    return warm


def _require_pair_transitions(train: Sequence[ProcessedTrial], pair: Pair) -> None:
    wanted = set(pair.transitions)
    for p in train:
        if p.trial.mode is not None and any(
            g.transition in wanted for g in gt_transitions(p.trial.mode, p.trial.time_s)
        ):
            return
    names = " or ".join(t.value for t in pair.transitions)
    raise PairNotTunable(
        f"no training trial contains a {names} ground-truth transition; "
        f"there is nothing to tune {pair.value} on"
    )
