"""Proposals proven on unseen trials; a flat optimum resolved to its centre, never an edge."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exotune.core.events import EventKind
from exotune.core.pipeline import ProcessedTrial, evaluate, process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.tuning import tune
from exotune.core.tuning.engine import proof_basis
from exotune.core.tuning.proof import judge_untrained
from exotune.core.tuning.robust import FINE_STEP, robust_point
from exotune.core.types import Mode, Pair, ThresholdSet, Transition
from exotune.core.verdict import judge
from factories import processed

BASE = ThresholdSet.default("ewalk")
W, SA = Mode.WALK.code, Mode.STAIR_ASCENT.code
MHF, HS = int(EventKind.MHF), int(EventKind.HS)


def swings(index: list[int], mhf_deg: list[float]) -> list[tuple[int, int, float]]:
    """Each MHF with the heel strike that ends its swing on its sample (ICF-2 2°): the FSM
    judges an MHF at that heel strike (events.swing_confirmed)."""
    return [e for k, v in zip(index, mhf_deg, strict=True) for e in ((k, MHF, v), (k, HS, 2.0))]


def stair_trial(name: str, ascent_mhf: float, walk_mhf: float = 30.0) -> ProcessedTrial:
    """Walk 3 s, stair ascent 5 s, walk 3 s at 100 Hz; a swing every second."""
    labels = [W] * 300 + [SA] * 500 + [W] * 300
    events = swings([k * 100 + 50 for k in range(3)], [walk_mhf] * 3)
    events += swings([300 + k * 100 + 10 for k in range(5)], [ascent_mhf] * 5)
    events += swings([800 + k * 100 + 10 for k in range(3)], [walk_mhf] * 3)
    return processed(
        labels, [e[0] for e in events], [e[1] for e in events], [e[2] for e in events], name=name
    )


# --- judge ------------------------------------------------------------------------------


def test_judge_names_each_regression_and_refuses_the_offer() -> None:
    trials = [stair_trial("t1", 48.0), stair_trial("t2", 47.0)]
    before = evaluate(trials, BASE.with_values({Transition.W_SA: 45.0, Transition.SA_W: 40.0}))
    after = evaluate(trials, BASE)  # W-SA 50.52: misses both ascents
    verdict = judge(before, after, basis="evaluation trials", trials=("t1", "t2"), changed=True)
    assert not verdict.offered
    assert any("loses 2 of 2 W-SA detection(s)" in r for r in verdict.regressions)
    assert any("in a wrong mode" in r for r in verdict.regressions)
    assert verdict.reason.startswith("Not offered: on the evaluation trials it loses 2 of 2 W-SA")
    data = verdict.to_dict()
    assert data["deltas"]["transitions"]["W-SA"] == {
        "total": 2,
        "before": 2,
        "after": 0,
        "delta": -2,
    }
    assert data["offered"] is False


def test_judge_offers_a_pure_gain_and_says_what_it_gains() -> None:
    trials = [stair_trial("t1", 48.0)]
    before = evaluate(trials, BASE)
    after = evaluate(trials, BASE.with_values({Transition.W_SA: 45.0, Transition.SA_W: 40.0}))
    verdict = judge(before, after, basis="leave-one-trial-out", trials=("t1",), changed=True)
    assert verdict.offered
    assert verdict.reason.startswith(
        "Offered: on held-out trials (leave-one-trial-out) it detects 1 more W-SA"
    )


def test_judge_refuses_false_switches_even_with_gains() -> None:
    # Gains W-SA, but one stair MHF below SA-W drops the FSM to walk mid-stair and back.
    trial = stair_trial("t1", 48.0)
    assert trial.trial.mode is not None
    index = np.r_[trial.events.index, 550, 550]
    order = np.argsort(index, kind="stable")
    flicker = processed(
        trial.trial.mode.tolist(),
        index[order],
        np.r_[trial.events.kind, MHF, HS][order],
        np.r_[trial.events.value, 41.0, 2.0][order],
        name="flicker",
    )
    before = evaluate([flicker], BASE)
    after = evaluate([flicker], BASE.with_values({Transition.W_SA: 45.0, Transition.SA_W: 42.0}))
    verdict = judge(before, after, basis="evaluation trials", trials=("flicker",), changed=True)
    assert verdict.gains
    assert any(r.startswith("adds 2 false switch(es)") for r in verdict.regressions)
    assert not verdict.offered


def test_judge_refuses_no_change_and_no_proof() -> None:
    trials = [stair_trial("t1", 48.0)]
    same = evaluate(trials, BASE)
    unchanged = judge(same, same, basis="evaluation trials", trials=("t1",), changed=False)
    assert (unchanged.offered, unchanged.reason) == (False, "Not offered: it changes no threshold.")
    nothing = judge(same, same, basis="evaluation trials", trials=("t1",), changed=True)
    assert nothing.reason == "Not offered: on the evaluation trials it changes nothing."
    none = judge(same, same, basis="none", trials=(), changed=True)
    assert not none.offered
    assert "no unseen trial" in none.reason


# --- robust choice ----------------------------------------------------------------------


@settings(max_examples=60, deadline=None)
@given(
    a0=st.floats(30.0, 60.0),
    wa=st.floats(1.0, 20.0),
    b0=st.floats(30.0, 60.0),
    wb=st.floats(1.0, 20.0),
    corner=st.booleans(),
)
def test_a_flat_minimum_resolves_to_its_centre_never_its_edge(
    a0: float, wa: float, b0: float, wb: float, corner: bool
) -> None:
    a1, b1 = min(a0 + wa, 65.0), min(b0 + wb, 65.0)

    def j(point: tuple[float, float]) -> float:
        a, b = point
        return 1.0 if (a0 <= a <= a1 and b0 <= b <= b1) else 2.0

    best = (a0, b0) if corner else (a1, b1)  # the search stopped on the plateau's edge
    choice = robust_point(j, Pair.STAIR_ASCENT, best, 1.0)
    a, b = choice.point
    step = FINE_STEP[Pair.STAIR_ASCENT]
    # The centre of the rectangle, to the grid's resolution (Ω's border is an edge too).
    half = min(a1 - a0, b1 - b0) / 2
    assert a0 <= a <= a1
    assert b0 <= b <= b1
    assert min(a - a0, a1 - a, b - b0, b1 - b) >= half - 1.5 * step - 1e-9
    assert choice.j == 1.0


def test_the_grid_finds_a_deeper_basin_than_a_stopped_search() -> None:
    def j(point: tuple[float, float]) -> float:
        a, b = point
        if 50 <= a <= 60 and 50 <= b <= 60:
            return 0.0
        return 1.0 if a < 40 else 2.0

    choice = robust_point(j, Pair.STAIR_ASCENT, (35.0, 35.0), 1.0)
    assert choice.point == (55.0, 55.0)
    assert choice.j == 0.0
    assert choice.moved


# --- the engine: which unseen trials prove it -------------------------------------------


def test_few_trials_are_proven_by_leave_one_trial_out() -> None:
    trials = [stair_trial("t1", 48.0), stair_trial("t2", 47.5)]
    assert proof_basis(trials[:1], trials[1:], Pair.STAIR_ASCENT) == "leave-one-trial-out"
    result = tune("gsa", Pair.STAIR_ASCENT, trials, BASE)
    assert result.proof is not None
    assert result.proof.basis == "leave-one-trial-out"
    assert result.proof.trials == ("t1", "t2")
    assert [t.name for t in result.after.trials] == ["t1", "t2"]
    # Each fold tuned on the other trial detects the held-out ascent the default misses.
    assert result.before.counts()[Transition.W_SA].correct == 0
    assert result.after.counts()[Transition.W_SA].correct == 2
    assert result.proof.offered, result.proof.reason
    assert any("leave-one-trial-out" in note for note in result.notes)


def test_a_single_trial_cannot_be_proven() -> None:
    result = tune("gsa", Pair.STAIR_ASCENT, [stair_trial("t1", 48.0)], BASE)
    assert result.proof is not None
    assert result.proof.basis == "none"
    assert not result.proof.offered


def test_a_proposal_that_changes_nothing_is_not_offered() -> None:
    # Ascent MHFs of 58° are detected with Table I already; J is flat around it.
    trials = [stair_trial(f"t{k}", 58.0) for k in range(1, 5)]
    result = tune("gsa", Pair.STAIR_ASCENT, trials, BASE)
    assert result.proof is not None
    assert not result.proof.offered


@pytest.fixture(scope="module")
def outliers() -> list[list[ProcessedTrial]]:
    cohort = simulate_cohort(4, seed=11, exo_model="ewalk", profile="outlier")
    return [[process_trial(t.trial, BASE) for t in trials] for _, trials in cohort]


@pytest.mark.parametrize("method", ["sba", "bo", "gsa"])
def test_whatever_is_offered_is_no_worse_on_unseen_trials(
    outliers: list[list[ProcessedTrial]], method: str
) -> None:
    # BO's GP fits cost most: two of the four subjects for it, all four for SBA and GSA.
    for subject in outliers[:2] if method == "bo" else outliers:
        for pair in Pair:
            try:
                result = tune(method, pair, subject, BASE, iterations=10)
            except ValueError:
                continue  # SBA refuses a subject it cannot estimate; that is its own test
            proof = result.proof
            assert proof is not None
            if not proof.offered:
                assert proof.reason.startswith("Not offered")
                continue
            before, after = result.before, result.after
            for t, c in before.counts().items():
                assert after.counts()[t].correct >= c.correct
            assert after.n_false_switches <= before.n_false_switches
            assert after.wrong_mode_s <= before.wrong_mode_s + 0.05


def test_a_set_none_trained_is_judged_on_every_trial_with_its_own_detector() -> None:
    """judge_untrained: every trial is unseen; each set runs with its band and detector."""
    trials = [
        t.trial
        for t in simulate_cohort(1, seed=1, exo_model="ewalk", profile="typical", n_trials=2)[0][1]
    ]
    worse = BASE.with_values({Transition.W_S: 60.0})
    verdict = judge_untrained(trials, BASE, worse)
    assert (verdict.basis, len(verdict.trials), verdict.changed) == ("labelled trials", 2, True)
    assert not verdict.offered
    assert any("W-S detection" in r for r in verdict.regressions), verdict.regressions
    assert verdict.reason.startswith("Not offered: on the subject's labelled trials it loses")
    assert verdict.before == evaluate(trials, BASE)  # the same core evaluation as everywhere
    assert verdict.after == evaluate(trials, worse)
    same = judge_untrained(trials, BASE, BASE)
    assert (same.changed, same.reason) == (False, "Not offered: it changes no threshold.")
    none = judge_untrained([], BASE, worse)
    assert (none.basis, none.offered, none.trials) == ("none", False, ())
    assert none.reason == (
        "Not offered: there is no unseen trial to prove it on (label more trials)."
    )
