"""Continuing a BO search on a grown data set (a personalization run's next step).

Checked against the objective itself: every earlier point's J is Objective(x) on the grown
trials; the search makes exactly len(earlier) + the new evaluations; on unchanged trials the
continuation is the uninterrupted search; the proposal is never worse in J than the candidate.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from threadpoolctl import threadpool_limits

from exotune.core.pipeline import ProcessedTrial, process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.tuning import (
    EARLIER,
    BayesianOptimizer,
    BoConfig,
    BoProgress,
    Objective,
    Observation,
    earlier_points,
    tune,
    tune_pairs,
    warm_start_points,
)
from exotune.core.types import Pair, ThresholdSet

BASE = ThresholdSet.default("ewalk")
PAIR = Pair.STAIR_DESCENT
FIRST, NEW = 8, 5


@pytest.fixture(autouse=True, scope="module")
def _one_blas_thread() -> Iterator[None]:
    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.fixture(scope="module")
def trials() -> list[ProcessedTrial]:
    """An outlier subject (small-step descent), three protocol trials."""
    [(_, sims)] = simulate_cohort(1, seed=1, exo_model="ewalk", profile="outlier", n_trials=3)
    return [process_trial(s.trial, BASE) for s in sims]


def _points(trace: list[dict[str, object]]) -> list[tuple[float, float]]:
    return [(float(r["thresholds"][0]), float(r["thresholds"][1])) for r in trace]  # type: ignore[index]


def test_earlier_points_append_the_candidate_only_when_it_is_new() -> None:
    previous = [(10.0, 9.0), (12.5, 8.0)]
    assert earlier_points(previous, (12.5, 8.0)) == previous
    assert earlier_points(previous, (11.0, 7.5)) == [*previous, (11.0, 7.5)]
    assert earlier_points(previous, None) == previous


def test_earlier_points_are_re_evaluated_on_the_grown_trials(
    trials: list[ProcessedTrial],
) -> None:
    step1 = tune("bo", PAIR, trials[:1], BASE, train=trials[:1], iterations=FIRST, proof="none")
    candidate = step1.thresholds[PAIR.transitions[0]], step1.thresholds[PAIR.transitions[1]]
    earlier = earlier_points(_points(step1.trace), candidate)
    told: list[BoProgress] = []
    step2 = tune(
        "bo",
        PAIR,
        trials[:2],
        BASE,
        train=trials[:2],
        iterations=len(earlier) + NEW,
        earlier=earlier,
        proof="none",
        on_iteration=told.append,
    )
    grown = Objective(trials[:2], PAIR, BASE, variant="strict")
    rows = step2.trace[: len(earlier)]
    assert [r["source"] for r in rows] == [EARLIER] * len(earlier)
    assert _points(rows) == earlier
    assert [r["j"] for r in rows] == [grown(x) for x in earlier]  # exactly, not approximately
    old = Objective(trials[:1], PAIR, BASE, variant="strict")
    assert any(grown(x) != old(x) for x in earlier)  # the data did grow
    assert step2.evaluations == len(earlier) + NEW
    assert len(step2.trace) == len(earlier) + NEW
    # Every evaluation, re-evaluated ones included, reaches the progress callback once.
    assert [p.iteration for p in told] == list(range(1, len(earlier) + NEW + 1))
    assert [p.source for p in told[: len(earlier)]] == [EARLIER] * len(earlier)
    # No Halton point again: the history holds more than n_initial_points.
    assert all(r["source"] == "model" for r in step2.trace[len(earlier) :])
    assert any("continued from" in n for n in step2.notes)
    # The proposal is no worse than the last candidate, both judged on the grown trials.
    proposal = step2.thresholds[PAIR.transitions[0]], step2.thresholds[PAIR.transitions[1]]
    assert grown(proposal) <= grown(candidate)


def test_on_unchanged_trials_the_continuation_is_the_uninterrupted_search(
    trials: list[ProcessedTrial],
) -> None:
    data = trials[:2]
    step1 = tune("bo", PAIR, data, BASE, train=data, iterations=FIRST, proof="none", seed=2)
    earlier = _points(step1.trace)
    step2 = tune(
        "bo",
        PAIR,
        data,
        BASE,
        train=data,
        iterations=FIRST + NEW,
        earlier=earlier,
        proof="none",
        seed=2,
    )
    whole = tune("bo", PAIR, data, BASE, train=data, iterations=FIRST + NEW, proof="none", seed=2)
    assert _points(step2.trace) == _points(whole.trace)
    assert [r["j"] for r in step2.trace] == [r["j"] for r in whole.trace]

    # The same with the optimizer by hand: after the same tells, the same first new ask.
    objective = Objective(data, PAIR, BASE, variant="strict")
    config = BoConfig(PAIR, iterations=FIRST + NEW, seed=2)
    warm = warm_start_points(data, PAIR, BASE, None, [])
    live = BayesianOptimizer(config, warm)
    for _ in range(FIRST):
        x, _source = live.ask()
        live.tell(x, objective(x))
    assert [o.x for o in live.history] == earlier
    assert live.ask()[0] == _points(step2.trace)[FIRST]


def test_a_resumed_step_does_not_evaluate_its_stored_points_again(
    trials: list[ProcessedTrial],
) -> None:
    data = trials[:2]
    step1 = tune("bo", PAIR, trials[:1], BASE, train=trials[:1], iterations=FIRST, proof="none")
    earlier = _points(step1.trace)
    grown = Objective(data, PAIR, BASE, variant="strict")
    # Interrupted after re-evaluating three earlier points: the rest is evaluated now.
    stored = [Observation(x, grown(x), EARLIER) for x in earlier[:3]]
    told: list[BoProgress] = []
    resumed = tune(
        "bo",
        PAIR,
        data,
        BASE,
        train=data,
        iterations=FIRST + NEW,
        earlier=earlier,
        history=stored,
        proof="none",
        on_iteration=told.append,
    )
    assert _points(resumed.trace[:FIRST]) == earlier
    assert [p.iteration for p in told] == list(range(4, FIRST + NEW + 1))
    # Interrupted after two new evaluations: nothing earlier is evaluated again.
    fresh = tune(
        "bo", PAIR, data, BASE, train=data, iterations=FIRST + NEW, earlier=earlier, proof="none"
    )
    history = [
        Observation(x, r["j"], r["source"])
        for x, r in zip(_points(fresh.trace[: FIRST + 2]), fresh.trace[: FIRST + 2], strict=True)
    ]
    told.clear()
    again = tune(
        "bo",
        PAIR,
        data,
        BASE,
        train=data,
        iterations=FIRST + NEW,
        earlier=earlier,
        history=history,
        proof="none",
        on_iteration=told.append,
    )
    assert [p.iteration for p in told] == list(range(FIRST + 3, FIRST + NEW + 1))
    assert _points(again.trace) == _points(fresh.trace)


def test_tune_pairs_continues_each_pair_with_its_own_iterations(
    trials: list[ProcessedTrial],
) -> None:
    pairs = [Pair.STAIR_ASCENT, Pair.STAIR_DESCENT]
    first = tune_pairs("bo", pairs, trials[:1], BASE, train=trials[:1], iterations=6, proof="none")
    earlier = {r.pair: _points(r.trace) for r in first.results}
    budget = {Pair.STAIR_ASCENT: 6 + 2, Pair.STAIR_DESCENT: 6 + 4}
    second = tune_pairs(
        "bo",
        pairs,
        trials[:2],
        BASE,
        train=trials[:2],
        iterations=99,
        earlier=earlier,
        iterations_by_pair=budget,
        proof="none",
    )
    assert {r.pair: r.evaluations for r in second.results} == budget
    for result in second.results:
        assert _points(result.trace[:6]) == earlier[result.pair]
