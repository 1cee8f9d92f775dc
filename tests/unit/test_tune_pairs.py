"""tune_pairs(): pairs in order with chained thresholds, one evaluation set, stop, resume."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import replace

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from exotune.core.pipeline import ProcessedTrial, evaluate, process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.tuning import (
    BoProgress,
    MultiPairResult,
    Observation,
    PairNotTunable,
    TuningError,
    population_stats,
    tune,
    tune_pairs,
)
from exotune.core.types import TRANSITIONS, Mode, Pair, ThresholdSet, Transition
from factories import processed

BASE = ThresholdSet.default("ewalk")
ALL = list(Pair)
ITERATIONS = 6


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread() -> Iterator[None]:
    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture(scope="module")
def subject() -> list[ProcessedTrial]:
    """One simulated outlier subject, five protocol trials (every trial has every transition)."""
    [(_, trials)] = simulate_cohort(1, seed=1, exo_model="ewalk", profile="outlier")
    return [process_trial(s.trial, BASE) for s in trials]


@pytest.fixture(scope="module")
def bo_run(subject: list[ProcessedTrial]) -> MultiPairResult:
    return tune_pairs("bo", ALL, subject, BASE, iterations=ITERATIONS, seed=3)


def _starts(run: MultiPairResult) -> tuple[list[ThresholdSet], ThresholdSet]:
    """Where each pair started, and the set: a pair not offered is not chained."""
    starts, current = [], run.base_thresholds
    for result in run.results:
        starts.append(current)
        assert result.proof is not None
        if result.proof.offered:
            current = result.thresholds
    return starts, current


def test_pairs_run_in_order_each_from_the_previous_result(bo_run: MultiPairResult) -> None:
    assert bo_run.ran == tuple(ALL)
    assert not bo_run.stopped
    starts, final = _starts(bo_run)
    assert any(r.proof is not None and r.proof.offered for r in bo_run.results)
    for start, result in zip(starts, bo_run.results, strict=True):
        # The first BO point is the current thresholds, i.e. the previous pair's result.
        go, back = result.pair.transitions
        assert result.trace[0]["source"] == "current"
        assert result.trace[0]["thresholds"] == [start[go], start[back]]
        # Only the pair's own two thresholds change.
        others = [t for t in TRANSITIONS if t not in (go, back)]
        assert all(result.thresholds[t] == start[t] for t in others)
    assert bo_run.thresholds == final
    for result in bo_run.results:
        assert result.proof is not None
        if result.proof.changed and not result.proof.offered:
            assert any(n.startswith(f"{result.pair.value} kept as it was: ") for n in bo_run.notes)
    assert bo_run.evaluations == 3 * ITERATIONS


def test_equals_calling_tune_per_pair_by_hand(
    subject: list[ProcessedTrial], bo_run: MultiPairResult
) -> None:
    thresholds = BASE
    for pair, result in zip(ALL, bo_run.results, strict=True):
        by_hand = tune("bo", pair, subject, thresholds, iterations=ITERATIONS, seed=3)
        assert by_hand.thresholds == result.thresholds
        assert by_hand.trace == result.trace
        assert by_hand.notes == result.notes
        assert by_hand.proof is not None
        if by_hand.proof.offered:
            thresholds = by_hand.thresholds
    assert bo_run.thresholds == thresholds


def test_before_and_after_are_on_the_trials_no_pair_trained_on(
    subject: list[ProcessedTrial], bo_run: MultiPairResult
) -> None:
    # The protocol's default split trains every pair on trials 1-2, so 3-5 evaluate.
    rest = subject[2:]
    assert [t.name for t in bo_run.after.trials] == [p.trial.name for p in rest]
    assert bo_run.before == evaluate(rest, BASE)
    assert bo_run.after == evaluate(rest, bo_run.thresholds)
    data = bo_run.to_dict()
    assert data["pair"] == "all"
    assert data["ran"] == data["pairs"] == [p.value for p in ALL]
    assert [r["pair"] for r in data["results"]] == data["pairs"]
    assert data["best_j"] is None
    assert set(data["best_j_by_pair"]) == set(data["pairs"])
    assert data["evaluations"] == 3 * ITERATIONS


W, S, SD = Mode.WALK.code, Mode.SIT.code, Mode.STAIR_DESCENT.code
SIT = [W] * 50 + [S] * 50 + [W] * 50
DESCENT = [W] * 50 + [SD] * 50 + [W] * 50


def test_evaluation_set_without_and_with_explicit_eval_trials() -> None:
    # Different pairs train on different trials: only s3 and d3 train no pair.
    trials = [
        processed(labels, name=name)
        for name, labels in (
            ("s1", SIT),
            ("d1", DESCENT),
            ("s2", SIT),
            ("d2", DESCENT),
            ("s3", SIT),
            ("d3", DESCENT),
        )
    ]
    pairs = [Pair.SIT, Pair.STAIR_DESCENT]
    run = tune_pairs("gsa", pairs, trials, BASE)
    assert [t.name for t in run.after.trials] == ["s3", "d3"]
    assert run.to_dict()["pair"] == "W-S/S-W+W-SD/SD-W"
    run = tune_pairs("gsa", pairs, trials, BASE, eval=[trials[4]])
    assert [t.name for t in run.after.trials] == ["s3"]
    # Every trial trains some pair: the set is proven by leave-one-trial-out instead, every
    # pair tuned on all four trials and each trial judged with the run made without it.
    run = tune_pairs("gsa", pairs, trials[:4], BASE)
    assert run.proof is not None
    assert run.proof.basis == "leave-one-trial-out"
    assert [t.name for t in run.after.trials] == ["s1", "d1", "s2", "d2"]
    assert any("leave-one-trial-out" in n for n in run.notes)
    # Without a proof, nothing is left to evaluate on, said in a note.
    run = tune_pairs("gsa", pairs, trials[:4], BASE, proof="none")
    assert run.after.trials == ()
    assert run.before.trials == ()
    assert any("no trial is left for evaluation" in n for n in run.notes)
    # A pair without data does not stop the others, nor train on the evaluation trials.
    run = tune_pairs("gsa", ALL, trials, BASE)
    assert run.ran == (Pair.SIT, Pair.STAIR_DESCENT)
    assert list(run.skipped) == [Pair.STAIR_ASCENT]
    assert [t.name for t in run.after.trials] == ["s3", "d3"]
    # An input no pair can be tuned on is refused before the first pair runs.
    with pytest.raises(TuningError, match=r"^no pair can be tuned on these trials \(W-S/S-W: "):
        tune_pairs("gsa", ALL, [processed([W] * 150, name="w")], BASE, on_iteration=_fail)
    with pytest.raises(TuningError, match="a pair is named twice"):
        tune_pairs("gsa", [Pair.SIT, "W-S"], trials, BASE)


def _fail(pair: Pair, progress: BoProgress) -> None:
    raise AssertionError(f"no pair should have run, but {pair} did ({progress})")


def test_a_stop_request_ends_the_current_pair_and_starts_no_other(
    subject: list[ProcessedTrial],
) -> None:
    seen: list[tuple[Pair, int]] = []
    stop_after: tuple[Pair, int] = (Pair.SIT, ITERATIONS)

    def on_iteration(pair: Pair, progress: BoProgress) -> None:
        seen.append((pair, progress.iteration))
        assert progress.total == ITERATIONS

    def should_stop() -> bool:
        return bool(seen) and seen[-1] == stop_after

    # The stop comes as pair 1 ends: pair 1 is complete, pair 2 never starts.
    run = tune_pairs(
        "bo",
        ALL,
        subject,
        BASE,
        iterations=ITERATIONS,
        seed=3,
        on_iteration=on_iteration,
        should_stop=should_stop,
    )
    assert run.ran == (Pair.SIT,)
    assert run.stopped
    assert run.results[0].evaluations == ITERATIONS
    assert any("stopped after W-S/S-W" in n for n in run.notes)
    assert run.to_dict()["ran"] == ["W-S/S-W"]
    # The stop comes mid-pair 2: pair 2 keeps what it has, pair 3 never starts.
    seen.clear()
    stop_after = (Pair.STAIR_ASCENT, 3)
    run = tune_pairs(
        "bo",
        ALL,
        subject,
        BASE,
        iterations=ITERATIONS,
        seed=3,
        on_iteration=on_iteration,
        should_stop=should_stop,
    )
    assert run.ran == (Pair.SIT, Pair.STAIR_ASCENT)
    assert run.stopped
    assert run.results[1].evaluations == 3
    assert any("W-SD/SD-W not tuned" in n for n in run.notes)
    assert run.after == evaluate(subject[2:], run.thresholds)


def test_resume_replays_each_pairs_history(
    subject: list[ProcessedTrial], bo_run: MultiPairResult
) -> None:
    def history(k: int, n: int) -> list[Observation]:
        rows = bo_run.results[k].trace[:n]
        return [Observation(tuple(r["thresholds"]), r["j"], r["source"]) for r in rows]

    new: list[tuple[Pair, int]] = []
    resumed = tune_pairs(
        "bo",
        ALL,
        subject,
        BASE,
        iterations=ITERATIONS,
        seed=3,
        histories={Pair.SIT: history(0, ITERATIONS), Pair.STAIR_ASCENT: history(1, 2)},
        on_iteration=lambda pair, p: new.append((pair, p.iteration)),
    )
    # Pair 1 replays to completion, pair 2 continues at its 3rd evaluation.
    assert new[0] == (Pair.STAIR_ASCENT, 3)
    assert len(new) == (ITERATIONS - 2) + ITERATIONS
    assert resumed.thresholds == bo_run.thresholds
    for a, b in zip(resumed.results, bo_run.results, strict=True):
        assert a.trace == b.trace


def _without_descent(trials: list[ProcessedTrial]) -> list[ProcessedTrial]:
    """The trials with their stair-descent labels turned into walk (no W-SD/SD-W left)."""
    out = []
    for p in trials:
        assert p.trial.mode is not None
        mode = np.where(p.trial.mode == SD, W, p.trial.mode).astype(np.int8)
        out.append(ProcessedTrial(replace(p.trial, mode=mode), p.events))
    return out


def test_all_pairs_tunes_the_pairs_with_data_and_notes_the_others(
    subject: list[ProcessedTrial],
) -> None:
    trials = _without_descent(subject)
    run = tune_pairs("gsa", ALL, trials, BASE)
    assert run.ran == (Pair.SIT, Pair.STAIR_ASCENT)
    reason = "none of the trials contains a W-SD ground-truth transition"
    assert reason in run.skipped[Pair.STAIR_DESCENT]
    assert run.notes[0].startswith(f"W-SD/SD-W not tuned: {reason}")
    for t in Pair.STAIR_DESCENT.transitions:
        assert run.thresholds[t] == BASE[t]
    data = run.to_dict()
    assert data["pair"] == "all"
    assert data["ran"] == ["W-S/S-W", "W-SA/SA-W"]
    assert list(data["skipped"]) == ["W-SD/SD-W"]
    # The same with explicit training trials: the skip names them.
    run = tune_pairs("gsa", ALL, trials, BASE, train=trials[:2], eval=trials[2:])
    assert "no training trial contains a W-SD or SD-W" in run.skipped[Pair.STAIR_DESCENT]
    assert run.after == evaluate(trials[2:], run.thresholds)
    # One pair asked for and nothing to tune it on: the pair's reason, as an error.
    with pytest.raises(PairNotTunable, match=rf"^W-SD/SD-W: {reason}"):
        tune_pairs("gsa", [Pair.STAIR_DESCENT], trials, BASE)


def test_all_pairs_sba_skips_a_pair_it_cannot_estimate(subject: list[ProcessedTrial]) -> None:
    packaged = population_stats("ewalk")
    stats = {t: s for t, s in packaged.stats.items() if t is not Transition.SD_W}
    run = tune_pairs("sba", ALL, subject, BASE, population=replace(packaged, stats=stats))
    assert run.ran == (Pair.SIT, Pair.STAIR_ASCENT)
    assert run.skipped == {Pair.STAIR_DESCENT: "SD-W: no population ICF statistics"}
    assert "W-SD/SD-W not tuned: SD-W: no population ICF statistics" in run.notes
    # An error about the input as a whole is not a skip: nothing runs.
    outside = BASE.with_values({Transition.SD_W: 30.0})
    with pytest.raises(TuningError, match="outside the search space"):
        tune_pairs("sba", ALL, subject, outside)
