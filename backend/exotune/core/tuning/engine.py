"""One entry point for the three tuning methods: input checks, train/eval split, accuracy."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from ..accuracy import AccuracyReport
from ..pipeline import ProcessedTrial, evaluate, process_trial
from ..trial import Trial, gt_transitions
from ..types import Pair, ThresholdSet, Transition
from ..verdict import WRONG_MODE_TOLERANCE_S, Verdict, judge
from .bo import BayesianOptimizer, run_bo
from .bo_state import BoConfig, BoState, Observation, Point, ProgressCallback
from .continuation import EARLIER, reevaluated
from .grid import grid_search
from .objective import DEFAULT_VARIANT, VARIANTS, Objective
from .population import PopulationStats, population_stats
from .proof import cross_validate
from .result import PairNotTunable, TuningError, TuningResult, trace_row
from .robust import robust_point
from .sba import sba_estimate

METHODS = ("sba", "bo", "gsa")
#: Default split: train on the trials holding the first this-many walk → class1 transitions.
N_TRAIN_TRANSITIONS = 2
TrialLike = Trial | ProcessedTrial
NO_EVAL_NOTE = "no trial is left for evaluation; accuracy before/after is empty"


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
        count = _count(p, go)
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
        notes.append(NO_EVAL_NOTE)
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
    objective: str = DEFAULT_VARIANT,
    history: Sequence[Observation] = (),
    earlier: Sequence[Point] = (),
    proof: str = "auto",
) -> TuningResult:
    """Tune one threshold pair of one subject with SBA, BO or GSA, and prove it on unseen trials.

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
        ``"strict"`` (default), ``"guarded"`` or ``"paper"``: the variant of J that BO
        and GSA minimize (see :mod:`exotune.core.tuning.objective`).
    history
        BO only: observations of an interrupted run of the same job (same trials,
        thresholds, settings and seed). The optimizer is rebuilt by replaying them
        (``BayesianOptimizer.from_state``) and the run continues where it stopped;
        ``on_iteration`` is called for the new evaluations only.
    earlier
        BO only: the points of a previous search of the pair on fewer trials (a
        personalization run's previous step, :mod:`.continuation`). Each is evaluated
        again on these training trials (source ``"earlier"``, reported to
        ``on_iteration``) and the search continues from them, up to ``iterations``
        evaluations in all; with ``history`` too, the earlier points it holds already
        are not evaluated again.
    proof
        How the proposal is judged on unseen trials (:mod:`.proof`). ``"auto"``: the
        evaluation split when it holds at least ``N_PROOF_TRANSITIONS`` of the pair's
        walk → class1 transitions (or was given explicitly); otherwise, when at least two
        labelled trials hold the pair's transitions, the proposal is tuned on all of them
        and proven by leave-one-trial-out cross-validation (each trial judged with the
        proposal of the same method run on the others). ``"split"``: the evaluation
        split only. ``"none"``: no verdict (before/after empty; the cross-validation's
        own folds). ``before``/``after`` of the result are the proof's reports.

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
    if (history or earlier) and method != "bo":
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
    if proof not in PROOFS:
        raise TuningError(f"unknown proof {proof!r}; use one of {list(PROOFS)}")
    train_set, eval_set, notes = _select_trials(trials, train, eval, pair, base_thresholds)
    basis = "evaluation trials"
    if proof != "none":
        explicit = bool(eval) or proof == "split"
        basis = proof_basis(train_set, eval_set, pair, explicit_eval=explicit)
        if basis == "leave-one-trial-out":
            train_set, eval_set = train_set + eval_set, []
            notes = [n for n in notes if n != NO_EVAL_NOTE]
            notes.append(
                f"too few {pair.transitions[0].value} transitions outside the training trials "
                "to prove the proposal there: it is tuned on all labelled trials and proven "
                "by leave-one-trial-out cross-validation"
            )
    search = _Search(
        method, pair, base_thresholds, objective, iterations, seed, n_initial_points, population
    )
    start = time.perf_counter()
    found = search.run(
        train_set,
        on_iteration=on_iteration,
        should_stop=should_stop,
        history=history,
        earlier=earlier,
    )
    seconds = time.perf_counter() - start
    notes += found.notes
    go, back = pair.transitions
    tuned = base_thresholds.with_values({go: found.best[0], back: found.best[1]})
    verdict = None
    if proof != "none":
        verdict = _prove(search, basis, train_set, eval_set, tuned, should_stop)
    return TuningResult(
        method=method,
        pair=pair,
        thresholds=tuned,
        before=verdict.before if verdict else evaluate([], base_thresholds),
        after=verdict.after if verdict else evaluate([], tuned),
        evaluations=found.evaluations,
        seconds=seconds,
        best_j=found.best_j,
        trace=found.trace,
        notes=notes,
        objective=objective,
        proof=verdict,
    )


#: The evaluation split proves a proposal when it holds at least this many of the pair's
#: walk → class1 transitions; with fewer, leave-one-trial-out cross-validation does.
N_PROOF_TRANSITIONS = 2
#: How ``tune`` proves a proposal (see its ``proof`` parameter).
PROOFS = ("auto", "split", "none")


def proof_basis(
    train: Sequence[ProcessedTrial],
    evaluation: Sequence[ProcessedTrial],
    pair: Pair,
    *,
    explicit_eval: bool = False,
) -> str:
    """Which unseen trials prove a proposal: the evaluation split, cross-validation, or none.

    With ``explicit_eval`` the evaluation trials do (``"none"`` when there are none).
    """
    return proof_basis_of(train, evaluation, (pair,), explicit_eval=explicit_eval)


def proof_basis_of(
    train: Sequence[ProcessedTrial],
    evaluation: Sequence[ProcessedTrial],
    pairs: Sequence[Pair],
    *,
    explicit_eval: bool = False,
) -> str:
    """:func:`proof_basis` for a set tuned on several pairs: their transitions pooled."""
    gos = [pair.transitions[0] for pair in pairs]
    held_out = sum(_count(p, go) for p in evaluation for go in gos)
    if explicit_eval:
        return "evaluation trials" if evaluation else "none"
    if held_out >= N_PROOF_TRANSITIONS:
        return "evaluation trials"
    wanted = {t for pair in pairs for t in pair.transitions}
    with_pair = [p for p in (*train, *evaluation) if any(_count(p, t) for t in wanted)]
    if len(with_pair) >= 2:
        return "leave-one-trial-out"
    return "evaluation trials" if held_out else "none"


def _count(p: ProcessedTrial, transition: Transition) -> int:
    """Ground-truth transitions of one type in a trial (0 without ground truth)."""
    mode = p.trial.mode
    if mode is None:
        return 0
    return sum(g.transition is transition for g in gt_transitions(mode, p.trial.time_s))


@dataclass
class _Found:
    """What one search chose on its training trials."""

    best: Point
    best_j: float
    evaluations: int
    trace: list[dict[str, Any]]
    notes: list[str]


@dataclass(frozen=True)
class _Search:
    """One method with its settings, runnable on any training set (the proof reruns it)."""

    method: str
    pair: Pair
    base: ThresholdSet
    objective: str
    iterations: int
    seed: int
    n_initial_points: int
    population: PopulationStats | None

    def run(
        self,
        train_set: list[ProcessedTrial],
        *,
        on_iteration: ProgressCallback | None = None,
        should_stop: Callable[[], bool] | None = None,
        history: Sequence[Observation] = (),
        earlier: Sequence[Point] = (),
    ) -> _Found:
        """Search, move a flat optimum to its centre, and never keep a harmful point."""
        base, pair = self.base, self.pair
        notes: list[str] = []
        objective_fn = Objective(train_set, pair, base, variant=self.objective)
        go, back = pair.transitions
        current: Point = (base[go], base[back])
        trace: list[dict[str, Any]] = []
        if self.method == "sba":
            stats = self.population or population_stats(base.exo_model)
            estimate = sba_estimate(train_set, pair, stats)
            best = estimate.values
            notes.extend(estimate.notes)
            evaluations, best_j = 0, objective_fn(best)  # J reported, not searched
        elif self.method == "gsa":
            grid = grid_search(
                objective_fn, pair, current, on_iteration=on_iteration, should_stop=should_stop
            )
            best, best_j, evaluations, trace = grid.best, grid.best_j, grid.evaluations, grid.trace
        else:
            if earlier:
                history = self._continued(objective_fn, earlier, history, on_iteration, notes)
            best, best_j, evaluations, trace = self._bo(
                train_set, objective_fn, notes, on_iteration, should_stop, history
            )
        if self.method != "sba":
            best, best_j = _centre(objective_fn, pair, best, best_j, notes)
        best, best_j = _do_no_harm(train_set, pair, base, best, best_j, trace, notes, objective_fn)
        return _Found(best, best_j, evaluations, trace, notes)

    def _continued(
        self,
        objective_fn: Objective,
        earlier: Sequence[Point],
        history: Sequence[Observation],
        on_iteration: ProgressCallback | None,
        notes: list[str],
    ) -> list[Observation]:
        """The earlier points re-evaluated on this training set, then the stored history."""
        out = reevaluated(
            objective_fn, earlier, history, total=self.iterations, on_iteration=on_iteration
        )
        n_earlier = sum(o.source == EARLIER for o in out)
        notes.append(f"continued from {n_earlier} earlier point(s), re-evaluated on these trials")
        return out

    def _bo(
        self,
        train_set: list[ProcessedTrial],
        objective_fn: Objective,
        notes: list[str],
        on_iteration: ProgressCallback | None,
        should_stop: Callable[[], bool] | None,
        history: Sequence[Observation],
    ) -> tuple[Point, float, int, list[dict[str, Any]]]:
        pair, base = self.pair, self.base
        go, back = pair.transitions
        warm = warm_start_points(train_set, pair, base, self.population, notes)
        config = BoConfig(
            pair, iterations=self.iterations, n_initial_points=self.n_initial_points, seed=self.seed
        )
        optimizer = (
            BayesianOptimizer.from_state(BoState(config, tuple(warm), tuple(history)))
            if history
            else BayesianOptimizer(config, warm)
        )
        resumed = sum(o.source != EARLIER for o in history)
        if resumed:
            notes.append(f"resumed after {resumed} stored evaluation(s)")
        run = run_bo(objective_fn, optimizer, on_iteration=on_iteration, should_stop=should_stop)
        best_obs = run.optimizer.best
        current: Point = (base[go], base[back])
        best, best_j = (best_obs.x, best_obs.y) if best_obs else (current, math.nan)
        trace = _bo_trace(run.optimizer.history)
        if run.stopped_early:
            notes.append(f"stopped after {len(trace)} of {self.iterations} iterations")
        return best, best_j, len(trace), trace


def _centre(
    objective_fn: Objective, pair: Pair, best: Point, best_j: float, notes: list[str]
) -> tuple[Point, float]:
    """Move the search's best point to the centre of J's near-optimal region (:mod:`.robust`).

    The trace keeps the search's own evaluations; the result's thresholds are the centre.
    """
    choice = robust_point(objective_fn, pair, best, best_j)
    if not choice.moved:
        return best, best_j
    notes.append(choice.note(pair, best))
    return choice.point, choice.j


def _prove(
    search: _Search,
    basis: str,
    train_set: list[ProcessedTrial],
    eval_set: list[ProcessedTrial],
    tuned: ThresholdSet,
    should_stop: Callable[[], bool] | None,
) -> Verdict:
    """Judge ``tuned`` on unseen trials: the evaluation split, or every trial left out in turn."""
    base, pair = search.base, search.pair
    changed = tuned.as_dict() != base.as_dict()
    if basis != "leave-one-trial-out":
        return judge(
            evaluate(eval_set, base),
            evaluate(eval_set, tuned),
            basis=basis,
            trials=tuple(_name(p) for p in eval_set),
            changed=changed,
        )
    go, back = pair.transitions

    def fit(rest: list[ProcessedTrial]) -> ThresholdSet:
        _require_pair_transitions(rest, pair)
        found = search.run(rest)
        return base.with_values({go: found.best[0], back: found.best[1]})

    return cross_validate(train_set, fit, base, changed=changed, should_stop=should_stop)


def _harm(train: Sequence[ProcessedTrial], a: AccuracyReport, after: ThresholdSet) -> str:
    """Why ``after`` is worse than the baseline report ``a`` on the training trials ('' if not).

    Worse means what :mod:`exotune.core.verdict` calls a regression: a transition of any
    type detected before is missed now, the FSM makes more false switches (in any mode,
    the pair's own included: a flicker from stair ascent to walk mid-stair is felt as two
    changes of assistance), or it spends more time in a wrong mode.
    """
    b = evaluate(train, after)
    ca, cb = a.counts(), b.counts()
    lost = sum(max(0, ca[t].correct - cb[t].correct) for t in ca)
    if lost:
        return f"would lose {lost} detection(s)"
    extra = b.n_false_switches - a.n_false_switches
    if extra > 0:
        return f"would add {extra} false FSM switch(es)"
    wrong = b.wrong_mode_s - a.wrong_mode_s
    if wrong > WRONG_MODE_TOLERANCE_S:
        return f"would add {wrong:.1f} s in a wrong mode"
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

    J weighs samples and switches, not detections: its minimum can trade a detection of
    another transition for many cheaper samples (e.g. an FSM that flickers into stair
    descent during level walking). A clinician should never be offered a set that loses
    what the current one finds, so the best-J point that does no harm (:func:`_harm`) is
    chosen instead, or the current thresholds are kept.
    """
    go, back = pair.transitions
    baseline = evaluate(train, base)

    def harm(point: Point) -> str:
        return _harm(train, baseline, base.with_values({go: point[0], back: point[1]}))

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

    The SBA point is eq. 5's own value, without SBA's margin step (BO's search and robust
    centre judge the margins with J). Why SBA was skipped is appended to ``notes``.
    """
    go, back = pair.transitions
    current: Point = (base[go], base[back])
    warm: list[tuple[Point, str]] = [(current, "current")]
    try:
        stats = population or population_stats(base.exo_model)
        estimate = sba_estimate(train, pair, stats, margin=False).values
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
