"""Objective J(TH): event-based evaluation against a literal per-sample oracle (Algorithm 2)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exotune.core.events import EventKind
from exotune.core.pipeline import ProcessedTrial, process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.tuning import ALPHA, C1, C2, Objective, TuningError, regularization
from exotune.core.tuning.objective import VARIANTS
from exotune.core.types import UNLABELLED, Mode, Pair, ThresholdSet
from factories import processed
from oracle import oracle_j

BASE = ThresholdSet.default("ewalk")
W, S, SA, SD = (m.code for m in (Mode.WALK, Mode.SIT, Mode.STAIR_ASCENT, Mode.STAIR_DESCENT))


def make_trial(
    events: Sequence[tuple[int, int, float]], labels: Sequence[int], name: str = "t"
) -> ProcessedTrial:
    """A processed trial from (index, kind, value) events and a per-sample GT list."""
    ordered = sorted(events, key=lambda e: e[0])
    index = [e[0] for e in ordered]
    kind = [e[1] for e in ordered]
    value = [e[2] for e in ordered]
    return processed(labels, index, kind, value, name=name)


# Values on a coarse grid so that event values often equal thresholds (strict comparisons).
GRID = [-60.0, -20.0, -4.32, 0.0, 2.5, 5.0, 9.62, 10.0, 12.5, 23.32, 40.0, 50.52, 51.21, 55.0, 60.0]
values = st.one_of(st.sampled_from(GRID), st.floats(-70, 80), st.just(float("nan")))


@st.composite
def trials_strategy(draw: st.DrawFn) -> ProcessedTrial:
    runs = draw(
        st.lists(
            st.tuples(st.sampled_from([UNLABELLED, W, S, SA, SD]), st.integers(1, 40)),
            min_size=1,
            max_size=8,
        ).filter(
            lambda rs: any(code != UNLABELLED for code, _ in rs) and sum(n for _, n in rs) >= 2
        )
    )
    labels = [code for code, length in runs for _ in range(length)]
    n = len(labels)
    events = draw(
        st.lists(
            st.tuples(st.integers(0, n - 1), st.sampled_from([int(k) for k in EventKind]), values),
            max_size=40,
        )
    )
    return make_trial(events, labels)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    trials=st.lists(trials_strategy(), min_size=1, max_size=3),
    pair=st.sampled_from(list(Pair)),
    a=st.one_of(st.sampled_from(GRID), st.floats(-70, 80)),
    b=st.one_of(st.sampled_from(GRID), st.floats(-70, 80)),
    others=st.lists(st.sampled_from(GRID), min_size=6, max_size=6),
    variant=st.sampled_from(VARIANTS),
)
def test_event_based_j_equals_per_sample_oracle(
    trials: list[ProcessedTrial],
    pair: Pair,
    a: float,
    b: float,
    others: list[float],
    variant: str,
) -> None:
    base = BASE.with_values(dict(zip(BASE.as_dict(), others, strict=True)))
    objective = Objective(trials, pair, base, variant=variant)
    go, back = pair.transitions
    expected = oracle_j(trials, pair, base.with_values({go: a, back: b}), variant)
    assert objective((a, b)) == pytest.approx(expected, abs=1e-9, rel=0)


def test_perfect_fsm_gives_zero() -> None:
    # GT: walk, descent from 30 to 60, walk again; HS events switch exactly there.
    labels = [W] * 30 + [SD] * 30 + [W] * 40
    events = [(10, int(EventKind.HS), 4.0), (30, int(EventKind.HS), 15.0)]
    events += [(45, int(EventKind.HS), 14.0), (60, int(EventKind.HS), 3.0)]
    events += [(80, int(EventKind.HS), 4.0)]
    trial = make_trial(events, labels)
    objective = Objective([trial], Pair.STAIR_DESCENT, BASE)
    pair_values = (BASE[Pair.STAIR_DESCENT.transitions[0]], BASE[Pair.STAIR_DESCENT.transitions[1]])
    assert objective(pair_values) == 0.0
    assert oracle_j([trial], Pair.STAIR_DESCENT, BASE) == 0.0


def test_late_detection_costs_c1_per_sample_and_late_return_c2() -> None:
    labels = [W] * 30 + [SD] * 30 + [W] * 40
    # Switch to descent 5 samples late, back to walk 7 samples late.
    events = [(35, int(EventKind.HS), 15.0), (67, int(EventKind.HS), 3.0)]
    trial = make_trial(events, labels)
    j = Objective([trial], Pair.STAIR_DESCENT, BASE)((10.0, 9.0))
    assert j == pytest.approx(5 * C1 + 7 * C2, abs=1e-12)


def test_c2_only_after_a_class1_epoch() -> None:
    # The FSM is in descent during the first walk (no penalty: no class1 epoch yet),
    # and again during the walk after the GT descent (penalized).
    labels = [W] * 20 + [SD] * 10 + [W] * 20
    events = [(5, int(EventKind.HS), 15.0), (20, int(EventKind.HS), 15.0)]
    events += [(45, int(EventKind.HS), 3.0)]
    trial = make_trial(events, labels)
    j = Objective([trial], Pair.STAIR_DESCENT, BASE)((10.0, 9.0))
    # FSM: walk 0-4, SD 5-44, walk 45-49. GT SD 20-29 fully matched; walk 30-44 penalized.
    assert j == pytest.approx(15 * C2, abs=1e-12)


def test_unlabelled_samples_add_nothing() -> None:
    labels = [W] * 10 + [UNLABELLED] * 20 + [SD] * 10 + [UNLABELLED] * 10 + [W] * 10
    events = [(5, int(EventKind.HS), 15.0)]  # descent from sample 5 to the end
    trial = make_trial(events, labels)
    j = Objective([trial], Pair.STAIR_DESCENT, BASE)((10.0, 9.0))
    assert j == pytest.approx(10 * C2, abs=1e-12)  # only the labelled final walk counts


def test_j_sums_over_trials_and_each_trial_restarts_in_walk() -> None:
    labels = [SD] * 10
    one = make_trial([], labels, "one")
    j1 = Objective([one], Pair.STAIR_DESCENT, BASE)((10.0, 9.0))
    j3 = Objective([one, one, one], Pair.STAIR_DESCENT, BASE)((10.0, 9.0))
    assert j1 == pytest.approx(10 * C1)
    assert j3 == pytest.approx(30 * C1)


@pytest.mark.parametrize(
    ("pair", "values", "expected"),
    [
        (Pair.STAIR_ASCENT, (50.0, 54.0), 0.0),
        (Pair.STAIR_ASCENT, (55.0, 55.0), 0.0),
        (Pair.STAIR_ASCENT, (60.0, 50.0), ALPHA / 2 * (25 + 25)),
        (Pair.STAIR_ASCENT, (65.0, 65.0), ALPHA / 2 * 200),
        (Pair.STAIR_DESCENT, (10.0, 5.0), 0.0),
        (Pair.STAIR_DESCENT, (2.0, 9.0), ALPHA / 2 * (9 + 16)),
        (Pair.STAIR_DESCENT, (0.0, 0.0), ALPHA / 2 * 50),
        (Pair.SIT, (-60.0, 60.0), 0.0),
    ],
)
def test_regularization_by_hand(pair: Pair, values: tuple[float, float], expected: float) -> None:
    assert regularization(pair, values) == pytest.approx(expected, abs=1e-15)
    # And it is what an objective with no penalized samples returns.
    empty = make_trial([], [W] * 5)
    assert Objective([empty], pair, BASE)(values) == pytest.approx(expected, abs=1e-15)


def test_counts_evaluations_and_builds_threshold_sets() -> None:
    objective = Objective([make_trial([], [W] * 5)], Pair.SIT, BASE)
    objective((1.0, 2.0))
    objective((1.0, 2.0))
    assert objective.n_evaluations == 2
    ths = objective.thresholds((1.0, 2.0))
    assert ths.values[:2] == (1.0, 2.0)
    assert ths.values[2:] == BASE.values[2:]


def test_unlabelled_trial_is_refused() -> None:
    trial = make_trial([], [UNLABELLED] * 10, "blank.csv")
    with pytest.raises(TuningError, match="blank.csv has no ground-truth labels"):
        Objective([trial], Pair.SIT, BASE)
    with pytest.raises(TuningError, match="at least one training trial"):
        Objective([], Pair.SIT, BASE)


@pytest.fixture(scope="module")
def cohort() -> list[list[ProcessedTrial]]:
    """Two typical and two outlier simulated subjects, two trials each."""
    out = []
    for exo in ("ewalk", "autonomyo"):
        base = ThresholdSet.default(exo)
        for _subject, trials in simulate_cohort(
            2, seed=11, exo_model=exo, profile="mixed", n_trials=2
        ):
            out.append([process_trial(s.trial, base) for s in trials])
    return out


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("pair", list(Pair))
def test_event_based_j_equals_oracle_on_simulated_subjects(
    cohort: list[list[ProcessedTrial]], pair: Pair, variant: str
) -> None:
    rng = np.random.default_rng(5)
    low, high = pair.bounds_deg
    go, back = pair.transitions
    for trials in cohort:
        base = ThresholdSet.default(trials[0].trial.exo_model)
        objective = Objective(trials, pair, base, variant=variant)
        points = [(base[go], base[back]), (low, low), (high, high)]
        points += [tuple(rng.uniform(low, high, 2)) for _ in range(4)]
        for a, b in points:
            expected = oracle_j(trials, pair, base.with_values({go: a, back: b}), variant)
            assert objective((a, b)) == pytest.approx(expected, abs=1e-9, rel=0)


def test_guarded_variant_charges_a_false_early_switch_the_paper_j_ignores() -> None:
    # GT: walk for 60 samples, then descent; the FSM enters descent at sample 10 (too early)
    # and returns to walk at 20: Algorithm 2 charges nothing for samples 10-19 (no class-1
    # epoch yet), the guarded variant charges C2 for each of them.
    labels = [W] * 60 + [SD] * 40
    trial = processed(labels, [10, 20], EventKind.HS, [15.0, 2.0], name="early")
    paper = Objective([trial], Pair.STAIR_DESCENT, BASE)((10.0, 9.0))
    guarded = Objective([trial], Pair.STAIR_DESCENT, BASE, variant="guarded")((10.0, 9.0))
    assert guarded - paper == pytest.approx(10 * 0.001, abs=1e-12)
    with pytest.raises(TuningError, match="unknown objective variant"):
        Objective([trial], Pair.STAIR_DESCENT, BASE, variant="exact")


def test_strict_charges_each_false_switch_a_second_of_class1() -> None:
    # GT: walk 0-0.99 s, stair ascent 1-5.99 s, walk 6-7 s (100 Hz). The FSM enters SA on time,
    # drops to walk mid-stair for 10 samples (an MHF below SA-W), climbs again, leaves on time.
    # Each MHF's swing ends in a heel strike on its sample (ICF-2 2°, no W-SD), which is
    # where the FSM judges the MHF (events.swing_confirmed).
    labels = [W] * 100 + [SA] * 500 + [W] * 100
    mhf, hs = int(EventKind.MHF), int(EventKind.HS)
    events = [
        e
        for k, v in ((100, 60.0), (350, 40.0), (360, 60.0), (600, 30.0))
        for e in ((k, mhf, v), (k, hs, 2.0))
    ]
    trial = make_trial(events, labels)
    pair_values = (50.0, 45.0)
    guarded = Objective([trial], Pair.STAIR_ASCENT, BASE, variant="guarded")(pair_values)
    strict = Objective([trial], Pair.STAIR_ASCENT, BASE, variant="strict")(pair_values)
    assert guarded == pytest.approx(10 * C1)
    # SA → walk at 3.5 s and walk → SA at 3.6 s match no transition (no heel strikes: the
    # window is 1.2 s after each label): two false switches.
    assert strict == pytest.approx(10 * C1 + 2 * C1 * 100 * 1.0)
    go, back = Pair.STAIR_ASCENT.transitions
    chosen = BASE.with_values({go: 50.0, back: 45.0})
    assert strict == pytest.approx(oracle_j([trial], Pair.STAIR_ASCENT, chosen, "strict"))
    # Missing the whole 5-s epoch (no switch at all) costs 500 · C1 = 2.5, more than detecting
    # it with the flicker (1.05), and a cleaner detection (SA-W = 35) costs nothing.
    missed = Objective([trial], Pair.STAIR_ASCENT, BASE, variant="strict")((65.0, 30.0))
    assert missed == pytest.approx(500 * C1 + regularization(Pair.STAIR_ASCENT, (65.0, 30.0)))
    assert missed > strict
    clean = Objective([trial], Pair.STAIR_ASCENT, BASE, variant="strict")((50.0, 35.0))
    assert clean == pytest.approx(0.0)


def test_strict_switch_cost_scales_with_the_sample_rate() -> None:
    labels = [W] * 400
    trial = make_trial([(100, int(EventKind.HS), 20.0)], labels)  # a false W → SD
    j = Objective([trial], Pair.STAIR_DESCENT, BASE, variant="strict")((10.0, 9.0))
    assert j == pytest.approx(300 * C2 + C1 * 100 * 1.0)
