"""Tune several threshold pairs one after another, each from the previous pair's result."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from functools import partial
from typing import Any

from ..accuracy import AccuracyReport, report_dict
from ..pipeline import ProcessedTrial, evaluate
from ..types import Pair, ThresholdSet
from ..verdict import Verdict, judge
from .bo_state import BoProgress, Observation, Point
from .engine import (
    METHODS,
    NO_EVAL_NOTE,
    TrialLike,
    _processor,
    _select_trials,
    proof_basis_of,
    tune,
)
from .grid import grid_axis
from .objective import DEFAULT_VARIANT, VARIANTS
from .population import PopulationStats
from .proof import cross_validate
from .result import PairNotTunable, TuningError, TuningResult

#: What a multi-pair run calls after every evaluation: the pair being tuned and its progress.
PairProgressCallback = Callable[[Pair, BoProgress], bool | None]


@dataclass(frozen=True)
class MultiPairResult:
    """Outcome of tuning several pairs in order, each starting from the previous result.

    Attributes
    ----------
    method
        ``"sba"``, ``"bo"`` or ``"gsa"``.
    pairs
        The pairs asked for, in the order they are tuned.
    results
        One :class:`TuningResult` per pair that ran, in order (fewer than ``pairs``
        when the run was stopped or a pair was skipped); each one's
        ``before``/``after`` is on that pair's own evaluation trials.
    base_thresholds
        The six thresholds the run started from.
    thresholds
        The six thresholds after the last pair that ran.
    before, after
        ``base_thresholds`` and ``thresholds`` on the unseen trials of ``proof``: one
        evaluation set shared by all pairs (the explicit evaluation trials, or else the
        trials that no pair used for training), or each trial with the set the run
        proposes without it (leave-one-trial-out).
    stopped
        True when a stop request ended the run before every pair had run to the end.
    notes
        Plain-language remarks about the run as a whole (each result has its own),
        among them one "<pair> not tuned: <reason>" per skipped pair.
    objective
        The variant of J that was minimized.
    proof
        The verdict on the final set (:class:`~exotune.core.verdict.Verdict`); None without a proof.
    skipped
        The pairs that could not be tuned on these trials, with the reason
        (:class:`~.result.PairNotTunable`); their thresholds are left as they were.
    """

    method: str
    pairs: tuple[Pair, ...]
    results: tuple[TuningResult, ...]
    base_thresholds: ThresholdSet
    thresholds: ThresholdSet
    before: AccuracyReport
    after: AccuracyReport
    stopped: bool = False
    notes: list[str] = field(default_factory=list)
    objective: str = DEFAULT_VARIANT
    proof: Verdict | None = None
    skipped: Mapping[Pair, str] = field(default_factory=dict)

    @property
    def ran(self) -> tuple[Pair, ...]:
        """The pairs that ran (the last one may have been stopped part-way)."""
        return tuple(r.pair for r in self.results)

    @property
    def evaluations(self) -> int:
        """Objective evaluations over all pairs."""
        return sum(r.evaluations for r in self.results)

    @property
    def seconds(self) -> float:
        """Search wall time over all pairs."""
        return sum(r.seconds for r in self.results)

    def to_dict(self) -> dict[str, Any]:
        """Return a JSON-ready dict; ``results`` holds each pair's :meth:`TuningResult.to_dict`.

        ``pair`` is ``"all"`` when all three pairs were asked for. ``best_j`` is None:
        the pairs' objectives are different functions, so there is no one best J
        (``best_j_by_pair`` has each).
        """
        everything = set(self.pairs) == set(Pair) and len(self.pairs) == len(Pair)
        return {
            "method": self.method,
            "pair": "all" if everything else "+".join(p.value for p in self.pairs),
            "pairs": [p.value for p in self.pairs],
            "ran": [p.value for p in self.ran],
            "stopped": self.stopped,
            "base_thresholds": self.base_thresholds.to_dict(),
            "thresholds": self.thresholds.to_dict(),
            "before": report_dict(self.before),
            "after": report_dict(self.after),
            "evaluations": int(self.evaluations),
            "seconds": float(self.seconds),
            "best_j": None,
            "best_j_by_pair": {r.pair.value: r.to_dict()["best_j"] for r in self.results},
            "objective": self.objective,
            "proof": self.proof.to_dict() if self.proof is not None else None,
            "notes": list(self.notes),
            "skipped": {p.value: reason for p, reason in self.skipped.items()},
            "results": [r.to_dict() for r in self.results],
        }


def tune_pairs(
    method: str,
    pairs: Sequence[Pair | str],
    trials: Sequence[TrialLike],
    base_thresholds: ThresholdSet,
    *,
    train: Sequence[TrialLike] | None = None,
    eval: Sequence[TrialLike] | None = None,  # shadows the builtin: the name tune() uses
    iterations: int = 30,
    seed: int = 0,
    on_iteration: PairProgressCallback | None = None,
    should_stop: Callable[[], bool] | None = None,
    histories: Mapping[Pair, Sequence[Observation]] | None = None,
    population: PopulationStats | None = None,
    n_initial_points: int = 5,
    objective: str = DEFAULT_VARIANT,
    proof: str = "auto",
    earlier: Mapping[Pair, Sequence[Point]] | None = None,
    iterations_by_pair: Mapping[Pair, int] | None = None,
) -> MultiPairResult:
    """Tune ``pairs`` in order with :func:`~.engine.tune`, chaining the thresholds.

    Pair *k* starts from the six thresholds pair *k − 1* proposed (the first from
    ``base_thresholds``), exactly as calling :func:`tune` by hand once per pair — except
    that a pair whose proposal is not offered on its own evaluation trials (its proof's
    verdict) is not chained: the set keeps that pair's thresholds as they were.

    Parameters
    ----------
    method, trials, base_thresholds, train, eval, iterations, seed, population, \
n_initial_points, objective
        As for :func:`~.engine.tune`, applied to every pair (``iterations`` per pair).
    pairs
        The pairs to tune, in order (``Pair`` or spellings ``Pair.parse`` accepts).
    on_iteration
        Called after every evaluation with the pair being tuned and its
        :class:`~.bo_state.BoProgress` (whose ``iteration`` counts within the pair).
    should_stop
        Stop request, checked before every evaluation (as by :func:`tune`) and
        between pairs: once it is true, the current pair ends with what it has and
        no further pair starts.
    histories
        BO only: each pair's stored observations of an interrupted run of the same
        job. A pair whose history is complete replays without new evaluations.
    earlier
        BO only: each pair's points of a previous search on fewer trials, evaluated again
        and continued from (``tune``'s ``earlier``, :mod:`.continuation`).
    iterations_by_pair
        BO only: evaluations of a pair, where it differs from ``iterations`` (a continued
        pair: its earlier points plus its new ones).
    proof
        How the final six thresholds are judged on unseen trials, as for :func:`tune`:
        the shared evaluation set when it holds enough of the tuned pairs' transitions,
        else leave-one-trial-out cross-validation of the whole multi-pair run (every
        pair then trains on all labelled trials), else no proof. Each pair's own result
        is judged on its own evaluation trials (``"split"``).

    Returns
    -------
    MultiPairResult
        The per-pair results, the final thresholds, and accuracy before/after on
        one evaluation set (see :class:`MultiPairResult`).

    Raises
    ------
    TuningError
        As :func:`tune`, prefixed with the pair it concerns (e.g. ``"W-SD/SD-W: ..."``),
        when no pair can be tuned, or when ``pairs`` is empty or names a pair twice.

    Notes
    -----
    A pair that cannot be tuned on these trials (:class:`~.result.PairNotTunable`: no
    labelled transition of it in the training trials, or no statistics-based estimate)
    is skipped, its thresholds kept, and the result says why in ``skipped`` and
    ``notes``; the other pairs are tuned. Only when no pair can be tuned is it an error
    (for one pair: that pair's reason). Trials are processed (event detection) once:
    detection depends on the band and detector settings only, which tuning a pair never
    changes.
    """
    method_key = method.strip().lower()
    if method_key not in METHODS:
        raise TuningError(f"unknown tuning method {method!r}; use one of {list(METHODS)}")
    if objective not in VARIANTS:
        raise TuningError(f"unknown objective {objective!r}; use one of {list(VARIANTS)}")
    order = _parse_pairs(pairs)

    processed = _processor(base_thresholds)
    pool = processed(trials)
    train_p = None if train is None else processed(train)
    eval_p = None if eval is None else processed(eval)
    skipped: dict[Pair, str] = {}
    eval_set = _shared_eval_set(pool, train_p, eval_p, order, base_thresholds, skipped)

    notes: list[str] = []
    single = len(order) == 1  # one pair: its own proof is the set's
    basis, pair_proof = "evaluation trials", proof if single or proof == "none" else "split"
    if proof != "none" and not single:
        trained = [p for p in pool if all(id(p) != id(q) for q in eval_set)]
        explicit = eval is not None or proof == "split"
        tunable = [p for p in order if p not in skipped]
        basis = proof_basis_of(trained, eval_set, tunable, explicit_eval=explicit)
    if basis == "leave-one-trial-out":
        train_p = [p for p in pool if p.trial.is_labelled]
        eval_p, eval_set, pair_proof = [], [], "none"
        notes.append(
            "too few transitions outside the training trials to prove the set there: every "
            "pair is tuned on all labelled trials and the set is proven by leave-one-trial-out "
            "cross-validation"
        )
    results, thresholds, stopped = _run_in_order(
        order,
        notes,
        base_thresholds,
        should_stop,
        on_iteration,
        iterations,
        chained=not single,
        tune_one=partial(
            tune,
            method_key,
            trials=pool,
            train=train_p,
            eval=eval_p,
            iterations=iterations,
            seed=seed,
            should_stop=should_stop,
            population=population,
            n_initial_points=n_initial_points,
            objective=objective,
            proof=pair_proof,
        ),
        histories=histories or {},
        skipped=skipped,
        earlier=earlier or {},
        iterations_by_pair=iterations_by_pair or {},
    )
    _refuse_if_nothing_ran(order, skipped, stopped=stopped, ran=bool(results))
    notes[:0] = [f"{p.value} not tuned: {why}" for p, why in skipped.items()]
    if not eval_set and basis != "leave-one-trial-out":
        notes.append(NO_EVAL_NOTE)
    verdict = results[0].proof if single and results else None
    if proof != "none" and not single:

        def refit(rest: list[ProcessedTrial]) -> ThresholdSet:
            return tune_pairs(
                method_key,
                order,
                rest,
                base_thresholds,
                train=rest,
                eval=[],
                iterations=iterations,
                seed=seed,
                population=population,
                n_initial_points=n_initial_points,
                objective=objective,
                proof="none",
                iterations_by_pair=iterations_by_pair,
            ).thresholds

        labelled = train_p or []
        verdict = _prove_set(
            basis, eval_set, labelled, base_thresholds, thresholds, refit, should_stop
        )
    return MultiPairResult(
        method=method_key,
        pairs=order,
        results=tuple(results),
        base_thresholds=base_thresholds,
        thresholds=thresholds,
        before=verdict.before if verdict else evaluate(eval_set, base_thresholds),
        after=verdict.after if verdict else evaluate(eval_set, thresholds),
        stopped=stopped,
        notes=notes,
        objective=objective,
        proof=verdict,
        skipped={p: skipped[p] for p in order if p in skipped},
    )


def _run_in_order(
    order: tuple[Pair, ...],
    notes: list[str],
    base: ThresholdSet,
    should_stop: Callable[[], bool] | None,
    on_iteration: PairProgressCallback | None,
    iterations: int,
    *,
    chained: bool,
    tune_one: Callable[..., TuningResult],
    histories: Mapping[Pair, Sequence[Observation]],
    skipped: dict[Pair, str],
    earlier: Mapping[Pair, Sequence[Point]],
    iterations_by_pair: Mapping[Pair, int],
) -> tuple[list[TuningResult], ThresholdSet, bool]:
    """Tune each pair from the set so far; ``(results, set, stopped)``; notes appended.

    A pair that cannot be tuned on these trials (:class:`PairNotTunable`) is added to
    ``skipped`` with the reason, and the run goes on with the next one.
    """
    results: list[TuningResult] = []
    thresholds = base
    for k, pair in enumerate(order):
        if pair in skipped:
            continue
        if k and should_stop is not None and should_stop():
            rest = ", ".join(p.value for p in order[k:])
            notes.append(f"stopped after {order[k - 1].value}; {rest} not tuned")
            return results, thresholds, True

        def tick(progress: BoProgress, pair: Pair = pair) -> bool | None:
            assert on_iteration is not None
            return on_iteration(pair, progress)

        try:
            result = tune_one(
                pair=pair,
                base_thresholds=thresholds,
                on_iteration=tick if on_iteration is not None else None,
                history=histories.get(pair, ()),
                earlier=earlier.get(pair, ()),
                iterations=iterations_by_pair.get(pair, iterations),
            )
        except PairNotTunable as exc:
            skipped[pair] = str(exc)
            continue
        except TuningError as exc:
            raise TuningError(f"{pair.value}: {exc}") from None
        results.append(result)
        if chained and result.proof is not None and not result.proof.offered:
            # A pair that is worse (or no better) on its unseen trials is not chained into
            # the set: the next pair starts from, and the set keeps, the thresholds before.
            if result.proof.changed:
                notes.append(f"{pair.value} kept as it was: {result.proof.reason}")
        else:
            thresholds = result.thresholds
        if _incomplete(result, iterations_by_pair.get(pair, iterations)):
            if k + 1 < len(order):
                rest = ", ".join(p.value for p in order[k + 1 :])
                notes.append(f"stopped during {pair.value}; {rest} not tuned")
            return results, thresholds, True
    return results, thresholds, False


def _parse_pairs(pairs: Sequence[Pair | str]) -> tuple[Pair, ...]:
    """The pairs in order; none, a bad spelling or a pair named twice is a TuningError."""
    try:
        order = tuple(p if isinstance(p, Pair) else Pair.parse(p) for p in pairs)
    except ValueError as exc:
        raise TuningError(str(exc)) from None
    if not order:
        raise TuningError("no pair to tune; name at least one")
    if len(set(order)) != len(order):
        raise TuningError(f"a pair is named twice: {[p.value for p in order]}")
    return order


def _prove_set(
    basis: str,
    eval_set: list[ProcessedTrial],
    labelled: list[ProcessedTrial],
    base: ThresholdSet,
    thresholds: ThresholdSet,
    refit: Callable[[list[ProcessedTrial]], ThresholdSet],
    should_stop: Callable[[], bool] | None,
) -> Verdict:
    """The final set on the shared evaluation trials, or the whole run cross-validated."""
    changed = thresholds.as_dict() != base.as_dict()
    if basis == "leave-one-trial-out":
        return cross_validate(labelled, refit, base, changed=changed, should_stop=should_stop)
    return judge(
        evaluate(eval_set, base),
        evaluate(eval_set, thresholds),
        basis=basis,
        trials=tuple(p.trial.name or "(unnamed trial)" for p in eval_set),
        changed=changed,
    )


def _refuse_if_nothing_ran(
    order: Sequence[Pair], skipped: Mapping[Pair, str], *, stopped: bool, ran: bool
) -> None:
    """Raise when every pair was skipped: the run would propose nothing."""
    if ran or stopped or len(skipped) < len(order):
        return
    if len(order) == 1:
        (pair,) = order
        raise PairNotTunable(f"{pair.value}: {skipped[pair]}")
    reasons = "; ".join(f"{p.value}: {skipped[p]}" for p in order)
    raise TuningError(f"no pair can be tuned on these trials ({reasons})")


def _incomplete(result: TuningResult, iterations: int) -> bool:
    """True when a stop request ended the pair's search before its end."""
    if result.method == "bo":
        return result.evaluations < iterations
    if result.method == "gsa":
        return result.evaluations < len(grid_axis(result.pair)) ** 2
    return False


def _shared_eval_set(
    pool: list[ProcessedTrial],
    train: list[ProcessedTrial] | None,
    evaluation: list[ProcessedTrial] | None,
    pairs: Sequence[Pair],
    base: ThresholdSet,
    skipped: dict[Pair, str],
) -> list[ProcessedTrial]:
    """The explicit evaluation trials, or else the trials no tuned pair trains on.

    Every pair's training set is decided as :func:`tune` decides it, so an input
    that cannot be tuned is refused before the first pair runs, and a pair without
    data for it is put in ``skipped`` (its trials then evaluate the others).
    """
    trained: set[int] = set()
    for pair in pairs:
        try:
            train_set, _, _ = _select_trials(pool, train, evaluation, pair, base)
        except PairNotTunable as exc:
            skipped[pair] = str(exc)
            continue
        except TuningError as exc:
            raise TuningError(f"{pair.value}: {exc}") from None
        trained |= {id(p) for p in train_set}
    if evaluation is not None:
        return evaluation
    return [p for p in pool if id(p) not in trained]
