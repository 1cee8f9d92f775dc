"""Grid search over Ω: grid sizes, tie-break, brute-force minimum, tune("gsa")."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from exotune.core.events import EventKind
from exotune.core.pipeline import ProcessedTrial
from exotune.core.tuning import (
    BoProgress,
    IcfSummary,
    Objective,
    PopulationStats,
    TuningError,
    grid_axis,
    grid_search,
    split_trials,
    tune,
)
from exotune.core.types import Mode, Pair, ThresholdSet, Transition
from factories import processed

BASE = ThresholdSet.default("ewalk")
W, SD = Mode.WALK.code, Mode.STAIR_DESCENT.code


@pytest.mark.parametrize(
    ("pair", "size", "low", "high"),
    [
        (Pair.SIT, 13, -60.0, 60.0),
        (Pair.STAIR_ASCENT, 15, 30.0, 65.0),
        (Pair.STAIR_DESCENT, 11, 0.0, 25.0),
    ],
)
def test_grid_sizes(pair: Pair, size: int, low: float, high: float) -> None:
    axis = grid_axis(pair)
    assert len(axis) == size
    assert axis[0] == low
    assert axis[-1] == high
    assert np.allclose(np.diff(axis), 10.0 if pair is Pair.SIT else 2.5)
    result = grid_search(lambda _x: 1.0, pair, (low, low))
    assert result.evaluations == size * size
    assert len(result.trace) == size * size


def test_ties_go_to_the_point_nearest_the_current_thresholds() -> None:
    result = grid_search(lambda _x: 1.0, Pair.STAIR_DESCENT, (10.37, 9.62))
    assert result.best == (10.0, 10.0)


def test_tie_between_two_distant_minima() -> None:
    def j(x: tuple[float, float]) -> float:
        return 0.0 if x in ((0.0, 0.0), (25.0, 22.5)) else 1.0

    assert grid_search(j, Pair.STAIR_DESCENT, (20.0, 20.0)).best == (25.0, 22.5)
    assert grid_search(j, Pair.STAIR_DESCENT, (3.0, 1.0)).best == (0.0, 0.0)


def descent_trials() -> list[ProcessedTrial]:
    """Two trials with W-SD / SD-W whose detection depends on both thresholds."""
    out = []
    for k, (go, back) in enumerate([(6.0, 4.0), (8.0, 2.0)]):
        labels = [W] * 200 + [SD] * 200 + [W] * 200
        idx = [100, 210, 300, 410, 500]
        value = [3.0 + k, go, 14.0, back, 3.5]
        out.append(processed(labels, idx, EventKind.HS, value, name=f"trial-{k + 1}"))
    return out


def test_equals_the_brute_force_minimum_of_the_objective() -> None:
    trials = descent_trials()
    objective = Objective(trials, Pair.STAIR_DESCENT, BASE)
    current = (BASE[Transition.W_SD], BASE[Transition.SD_W])
    result = grid_search(objective, Pair.STAIR_DESCENT, current)
    axis = grid_axis(Pair.STAIR_DESCENT)
    brute = {(a, b): objective((a, b)) for a, b in itertools.product(axis.tolist(), repeat=2)}
    j_min = min(brute.values())
    assert result.best_j == j_min
    assert brute[result.best] == j_min
    minimizers = [p for p, j in brute.items() if j == j_min]
    nearest = min(minimizers, key=lambda p: np.hypot(p[0] - current[0], p[1] - current[1]))
    assert result.best == nearest
    i_x, i_y = axis.tolist().index(2.5), axis.tolist().index(20.0)
    assert result.j_grid[i_y, i_x] == brute[(2.5, 20.0)]


def test_callback_sees_every_point_and_can_stop() -> None:
    seen: list[BoProgress] = []

    def on_iteration(p: BoProgress) -> bool:
        seen.append(p)
        return p.iteration < 10

    result = grid_search(
        lambda x: x[0] + x[1], Pair.STAIR_DESCENT, (5.0, 5.0), on_iteration=on_iteration
    )
    assert result.stopped_early
    assert result.evaluations == 10 == len(seen)
    assert seen[-1].total == 121
    assert result.best == (0.0, 0.0)
    assert [p.best_j for p in seen] == sorted((p.best_j for p in seen), reverse=True)
    stopped = grid_search(lambda _x: 0.0, Pair.SIT, (0.0, 0.0), should_stop=lambda: True)
    assert stopped.evaluations == 0
    assert stopped.best == (0.0, 0.0)


def test_tune_gsa_result() -> None:
    trials = descent_trials() + descent_trials()
    result = tune("gsa", "W-SD/SD-W", trials, BASE)
    assert result.method == "gsa"
    assert result.evaluations == 121
    assert result.thresholds.values[:4] == BASE.values[:4]
    objective = Objective(trials[:2], Pair.STAIR_DESCENT, BASE, variant=result.objective)
    assert result.best_j <= objective(result.pair_values)
    data = result.to_dict()
    assert set(data) >= {"method", "pair", "thresholds", "before", "after", "evaluations"}
    assert set(data) >= {"seconds", "best_j", "trace"}
    assert data["pair"] == "W-SD/SD-W"
    assert data["trace"][0] == {
        "iteration": 1,
        "thresholds": [0.0, 0.0],
        "j": data["trace"][0]["j"],
        "best_j": data["trace"][0]["j"],
        "source": "grid",
    }
    # Default split: the first two trials hold the first two W-SD transitions.
    assert [t["name"] for t in data["after"]["trials"]] == ["trial-1", "trial-2"]


# --- tune(): split and input checks (GSA is the fastest method to drive them) ---


def labelled(name: str, labels: list[int]) -> ProcessedTrial:
    """A trial with ground truth ``labels`` and no events."""
    return processed(labels, name=name)


ONE_DESCENT = [W] * 50 + [SD] * 50 + [W] * 50
TWO_DESCENTS = ONE_DESCENT + [SD] * 50 + [W] * 50
WALK_ONLY = [W] * 150


def names(trials: list[ProcessedTrial]) -> list[str]:
    return [p.trial.name for p in trials]


def test_default_split_trains_on_the_first_two_walk_to_class1_transitions() -> None:
    five = [labelled(f"t{k}", ONE_DESCENT) for k in range(1, 6)]
    train, evaluation, notes = split_trials(five, Pair.STAIR_DESCENT)
    assert names(train) == ["t1", "t2"]
    assert names(evaluation) == ["t3", "t4", "t5"]
    assert notes == []
    mixed = [
        labelled("walk", WALK_ONLY),
        labelled("two", TWO_DESCENTS),
        labelled("one", ONE_DESCENT),
    ]
    train, evaluation, _ = split_trials(mixed, Pair.STAIR_DESCENT)
    assert names(train) == ["two"]
    assert names(evaluation) == ["walk", "one"]
    train, evaluation, notes = split_trials([labelled("one", ONE_DESCENT)], Pair.STAIR_DESCENT)
    assert names(train) == ["one"]
    assert evaluation == []
    assert any("only 1 W-SD" in n for n in notes)
    assert any("no trial is left" in n for n in notes)


def test_explicit_train_or_eval_takes_the_rest_for_the_other() -> None:
    trials = [labelled(f"t{k}", ONE_DESCENT) for k in range(1, 4)]
    result = tune("gsa", Pair.STAIR_DESCENT, trials, BASE, train=[trials[2]])
    assert [t.name for t in result.after.trials] == ["t1", "t2"]
    result = tune("gsa", Pair.STAIR_DESCENT, trials, BASE, eval=[trials[0]])
    assert [t.name for t in result.after.trials] == ["t1"]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"method": "simplex"}, "unknown tuning method"),
        ({"pair": "W-X"}, "unknown transition pair"),
        ({"base": BASE.with_values({Transition.W_SD: 30.0})}, r"W-SD = 30.0 is outside \[0, 25\]"),
        ({"train": [], "eval": "all"}, "training set is empty"),
        ({"train": "walk"}, "no training trial contains a W-SD or SD-W"),
        ({"trials": "walk"}, "none of the trials contains a W-SD"),
        ({"trials": "unlabelled"}, "has no ground-truth labels"),
        ({"train": "unlabelled"}, "training trial blank.csv has no ground-truth labels"),
        ({"method": "bo", "iterations": 1, "population": True}, "cannot even try the 2"),
    ],
)
def test_bad_input_gives_a_clear_error(kwargs: dict[str, object], match: str) -> None:
    trials = descent_trials()
    named = {
        "walk": [labelled("walk.csv", WALK_ONLY)],
        "unlabelled": [labelled("blank.csv", [-1] * 100)],
        "all": trials,
    }

    def pick(key: str) -> object:
        value = kwargs.get(key)
        return named[value] if isinstance(value, str) else value

    population = PopulationStats(
        "ewalk",
        {Transition.W_SD: IcfSummary(7.0, 1.0, 50), Transition.SD_W: IcfSummary(3.0, 1.0, 50)},
        thresholds=BASE.as_dict(),
    )
    with pytest.raises(TuningError, match=match):
        tune(
            str(kwargs.get("method", "gsa")),
            str(kwargs.get("pair", "SD")),
            pick("trials") if "trials" in kwargs else trials,
            kwargs.get("base", BASE),
            train=pick("train"),
            eval=pick("eval"),
            iterations=int(kwargs.get("iterations", 30)),
            population=population if kwargs.get("population") else None,
        )


def test_tuning_never_proposes_a_pair_that_loses_other_detections() -> None:
    """Misaligned subjects: the lowest-J W-SA/SA-W pair breaks other transitions; never offer it."""
    from exotune.core.sim import simulate_cohort

    cohort = simulate_cohort(10, seed=0, exo_model="ewalk", profile="outlier")
    guarded = 0
    for params, sims in cohort:
        if params.outlier_kind != "misaligned":
            continue
        trials = [s.trial for s in sims]
        result = tune("gsa", Pair.STAIR_ASCENT, trials, BASE)
        before, after = result.before.counts(), result.after.counts()
        assert sum(max(0, before[t].correct - after[t].correct) for t in before) == 0
        guarded += any("does no harm" in note for note in result.notes)
    assert guarded >= 1  # the guard really acted on at least one subject
