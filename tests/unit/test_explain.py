"""Why the FSM switched or not (core/explain.py): decisions, and one line per outcome.

Hand-built event streams pin the sentences; a property test and simulated and real
recordings pin that the fired decisions are exactly ``fsm.replay``'s switches.
"""

from __future__ import annotations

import math
from functools import cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exotune.core.events import EventKind, EventStream, detect_events
from exotune.core.explain import Outcome, decisions, explain, switches
from exotune.core.fsm import Timeline, replay
from exotune.core.pipeline import process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import read_trial
from exotune.core.types import MODES, SEARCH_SPACE, TRANSITIONS, Mode, ThresholdSet, Transition
from factories import event_stream

FS = 100.0
N = 2000  # 20 s
TH = ThresholdSet.default("ewalk")
MHF, HS, UP, DOWN = EventKind.MHF, EventKind.HS, EventKind.THR_UP, EventKind.THR_DOWN


def trial_with_gt(changes: list[tuple[float, Mode]]) -> Trial:
    """Walk from 0 s, then each ``(time, mode)`` of ``changes``."""
    t = np.arange(N) / FS
    mode = np.full(N, Mode.WALK.code, dtype=np.int8)
    for t0, m in changes:
        mode[t >= t0] = m.code
    return Trial(t, np.zeros(N), np.ones(N), mode=mode, metadata={"sample_rate_hz": "100"})


def events(rows: list[tuple[float, EventKind, float]]) -> EventStream:
    """Events at ``(time s, kind, ICF value)``, at 100 Hz."""
    return event_stream(
        [round(t * FS) for t, _, _ in rows],
        [int(k) for _, k, _ in rows],
        [v for _, _, v in rows],
        n_samples=N,
    )


def texts(trial: Trial, stream: EventStream, th: ThresholdSet = TH) -> dict[Outcome, list[str]]:
    out: dict[Outcome, list[str]] = {}
    for f in explain(trial, stream, th).findings:
        out.setdefault(f.outcome, []).append(f.text())
    return out


# --- hand-built streams -------------------------------------------------------------------


def test_a_missed_transition_names_the_icf_and_the_threshold() -> None:
    trial = trial_with_gt([(5.0, Mode.STAIR_ASCENT)])
    stream = events([(5.1, MHF, 47.9), (5.2, HS, 5.0)])
    (line,) = texts(trial, stream)[Outcome.MISSED]
    assert line == (
        "missed walk → stair ascent at 5.00 s: "
        "ICF-1 = 47.9° < W-SA 50.52° at MHF 5.10 s (judged at HS 5.20 s)"
    )


def test_of_several_judged_events_the_closest_to_firing_is_named() -> None:
    trial = trial_with_gt([(5.0, Mode.STAIR_ASCENT)])
    stream = events(
        [(4.6, MHF, 40.0), (4.7, HS, 5.0), (5.1, MHF, 49.0), (5.2, HS, 5.0), (5.6, MHF, 45.0)]
        + [(5.7, HS, 5.0)]
    )
    (line,) = texts(trial, stream)[Outcome.MISSED]
    assert "ICF-1 = 49.0° < W-SA 50.52° at MHF 5.10 s" in line
    # stride 0.5 s: the window ends at 5.50 s, before the third MHF is judged (5.70 s)
    assert "(the closest of 2 MHFs judged in the window 4.00–5.50 s)" in line


def test_a_false_switch_names_the_event_that_fired() -> None:
    trial = trial_with_gt([])
    th = TH.with_values({Transition.W_S: 20.0})
    found = texts(trial, events([(3.0, UP, 25.1)]), th)
    assert found[Outcome.FALSE_SWITCH] == [
        "false switch walk → sit at 3.00 s (labelled walk): "
        "ICF-3 = 25.1°/s > W-S 20.00°/s at THR_UP 3.00 s"
    ]


def test_a_missed_transition_in_a_wrong_mode_says_which_mode() -> None:
    trial = trial_with_gt([(5.0, Mode.STAIR_ASCENT), (10.0, Mode.WALK)])
    stream = events([(2.0, UP, 30.0), (5.1, MHF, 60.0), (5.2, HS, 5.0)])
    found = texts(trial, stream)
    assert (
        "missed walk → stair ascent at 5.00 s: the FSM was in sit (since 2.00 s), not walk, "
        "so W-SA was not judged in 4.00–6.20 s"
    ) in found[Outcome.MISSED]


def test_a_late_switch_is_one_late_detection_not_also_a_false_switch() -> None:
    trial = trial_with_gt([(5.0, Mode.STAIR_ASCENT), (12.0, Mode.WALK)])
    stream = events([(5.1, MHF, 47.9), (5.2, HS, 5.0), (8.0, MHF, 55.0), (8.1, HS, 5.0)])
    result = explain(trial, stream, TH)
    assert result.accuracy is not None
    assert len(result.accuracy.false_switches) == 1  # to the accuracy the late switch is false
    outcomes = [f.outcome for f in result.findings]
    assert Outcome.FALSE_SWITCH not in outcomes
    (late,) = (f for f in result.findings if f.outcome is Outcome.LATE)
    assert late.switch_time_s == pytest.approx(8.1)
    assert late.text().startswith(
        "late walk → stair ascent at 5.00 s: switched only at 8.10 s (+3.10 s, window +2.90 s) "
        "on ICF-1 = 55.0° > W-SA 50.52° at MHF 8.00 s (judged at HS 8.10 s); "
        "in the window ICF-1 = 47.9° < W-SA 50.52° at MHF 5.10 s"
    )


def test_a_stay_in_another_mode_inside_the_window_is_named() -> None:
    """An MHF confirmed while the FSM sat (a false sit) was not judged: say that, not "no HS"."""
    trial = trial_with_gt([(5.0, Mode.STAIR_ASCENT)])
    stream = events(
        [(4.5, UP, 30.0), (4.6, MHF, 60.0), (4.7, HS, 5.0), (4.8, DOWN, -30.0)]
        + [(7.0, HS, math.nan)]
    )
    (line,) = texts(trial, stream)[Outcome.MISSED]
    assert line == (
        "missed walk → stair ascent at 5.00 s: no MHF judged in 4.00–7.30 s; "
        "the FSM was in sit 4.50–4.80 s, not walk"
    )


def test_an_mhf_no_heel_strike_confirmed_is_named_as_never_judged() -> None:
    trial = trial_with_gt([(5.0, Mode.STAIR_ASCENT)])
    stream = events([(5.1, MHF, 60.0), (5.2, HS, math.nan)])
    (line,) = texts(trial, stream)[Outcome.MISSED]
    assert line == (
        "missed walk → stair ascent at 5.00 s: no MHF judged in 4.00–6.20 s; "
        "the MHF at 5.10 s had no heel strike ending its swing"
    )


def test_a_detection_says_when_and_on_what() -> None:
    trial = trial_with_gt([(5.0, Mode.STAIR_DESCENT)])
    stream = events([(5.0, MHF, 30.0), (5.15, HS, 14.2)])
    (line,) = texts(trial, stream)[Outcome.DETECTED]
    assert line == (
        "walk → stair descent labelled at 5.00 s, detected at 5.15 s (+0.15 s): "
        "ICF-2 = 14.2° > W-SD 10.37° at HS 5.15 s (MHF 5.00 s)"
    )


def test_times_count_from_the_origin_given() -> None:
    trial = trial_with_gt([(5.0, Mode.STAIR_ASCENT)])
    (finding,) = explain(trial, events([(5.1, MHF, 47.9), (5.2, HS, 5.0)]), TH).findings
    assert finding.text(origin_s=1.0).startswith("missed walk → stair ascent at 4.00 s")
    assert "at MHF 4.10 s (judged at HS 4.20 s)" in finding.text(origin_s=1.0)


def test_each_decision_lists_the_events_that_fed_it() -> None:
    stream = events([(1.0, MHF, 30.0), (1.1, HS, 4.0), (2.0, UP, 10.0), (3.0, HS, math.nan)])
    found = decisions(stream, TH)
    mhf, hs, up, nan_hs = found
    assert [(e.kind, e.time_s) for e in mhf.inputs] == [(MHF, 1.0), (HS, 1.1)]
    assert mhf.time_s == pytest.approx(1.1)  # judged at the heel strike
    assert [e.kind for e in hs.inputs] == [MHF, HS]
    assert [e.kind for e in up.inputs] == [UP]
    assert nan_hs.kind is HS
    assert math.isnan(nan_hs.value)
    assert not nan_hs.fired
    assert "n/a" in nan_hs.text()
    assert all(d.state is Mode.WALK for d in found)  # nothing fired: W-SA 50.52, W-SD 10.37


def test_events_without_a_rule_in_the_state_are_not_decisions() -> None:
    stream = events([(1.0, DOWN, -30.0), (2.0, UP, 50.0), (3.0, UP, 50.0), (3.5, MHF, 60.0)])
    found = decisions(stream, TH)
    assert [(d.state, d.kind) for d in found] == [(Mode.WALK, UP)]  # in sit: only THR_DOWN


def test_a_timeline_of_other_thresholds_is_refused() -> None:
    trial = trial_with_gt([])
    stream = events([(3.0, UP, 25.1)])
    other = Timeline(np.zeros(0, dtype=np.int64), np.asarray([0], dtype=np.int8), N)
    with pytest.raises(ValueError, match="not the replay"):
        explain(trial, stream, TH.with_values({Transition.W_S: 20.0}), other)


def test_an_unlabelled_trial_has_decisions_and_no_findings() -> None:
    t = np.arange(N) / FS
    trial = Trial(t, np.zeros(N), np.ones(N))
    result = explain(trial, events([(3.0, UP, 25.1)]), TH)
    assert len(result.decisions) == 1
    assert result.findings == ()
    assert result.accuracy is None


# --- fired decisions are replay's switches ------------------------------------------------


@st.composite
def streams(draw: st.DrawFn) -> EventStream:
    slots = draw(
        st.lists(
            st.tuples(st.integers(1, 60), st.sampled_from(list(EventKind))),
            unique=True,
            max_size=40,
        )
    )
    slots.sort()
    values = []
    for _, kind in slots:
        if kind is MHF:
            values.append(draw(st.floats(20.0, 80.0)))
        elif kind is HS:
            values.append(draw(st.one_of(st.just(math.nan), st.floats(-5.0, 30.0))))
        else:
            values.append(draw(st.floats(-80.0, 80.0)))
    return event_stream([i for i, _ in slots], [int(k) for _, k in slots], values, n_samples=80)


@st.composite
def threshold_sets(draw: st.DrawFn) -> ThresholdSet:
    values = {t: draw(st.floats(*SEARCH_SPACE[t.pair])) for t in TRANSITIONS}
    return TH.with_values(values)


@settings(max_examples=400, deadline=None)
@given(stream=streams(), th=threshold_sets(), initial=st.sampled_from(MODES))
def test_fired_decisions_are_the_replay_switches(
    stream: EventStream, th: ThresholdSet, initial: Mode
) -> None:
    found = decisions(stream, th, initial=initial)
    assert switches(found) == replay(stream, th, initial=initial).switches()
    state = initial
    for d in found:  # each decision is judged in the state the previous ones left
        assert d.state is state
        state = d.transition.target if d.fired else state


@cache
def simulated() -> tuple[Trial, ...]:
    out: list[Trial] = []
    for seed, profile in ((11, "typical"), (12, "outlier")):
        cohort = simulate_cohort(2, seed=seed, exo_model="ewalk", profile=profile, n_trials=1)
        out.extend(t.trial for _, trials in cohort for t in trials)
    return tuple(out)


SETS = (
    TH,
    TH.with_values({Transition.W_SA: 40.0, Transition.SA_W: 45.0, Transition.W_S: 60.0}),
    TH.with_values({Transition.W_SD: 5.0, Transition.SD_W: 20.0, Transition.S_W: -40.0}),
)


@pytest.mark.parametrize("th", SETS)
def test_on_simulated_trials_every_outcome_is_explained_once(th: ThresholdSet) -> None:
    for trial in simulated():
        processed = process_trial(trial, th)
        timeline = replay(processed.events, th)
        result = explain(trial, processed.events, th, timeline)
        assert switches(result.decisions) == timeline.switches()
        accuracy = result.accuracy
        assert accuracy is not None
        labelled = [f for f in result.findings if f.outcome is not Outcome.FALSE_SWITCH]
        assert len(labelled) == len(accuracy.detections)
        late = sum(f.outcome is Outcome.LATE for f in result.findings)
        false = sum(f.outcome is Outcome.FALSE_SWITCH for f in result.findings)
        assert false + late == len(accuracy.false_switches)
        missed = sum(not d.detected for d in accuracy.detections)
        assert sum(f.outcome in (Outcome.MISSED, Outcome.LATE) for f in labelled) == missed
        for f in result.findings:
            line = f.text()
            assert "\n" not in line
            assert line
            if f.outcome is Outcome.FALSE_SWITCH:
                assert f.decisions
                assert f.decisions[0].fired


def test_on_the_real_recording_fired_decisions_are_the_replay_switches(data_dir: Path) -> None:
    recording = read_trial(data_dir / "opensim_subject01_walk1.csv")
    stream = detect_events(recording, (62.0, 75.0))
    for th in (TH, TH.with_values({Transition.W_SD: 0.0}), TH.with_values({Transition.W_SA: 25.0})):
        found = decisions(stream, th)
        assert switches(found) == replay(stream, th).switches()
    # W-SD at 0: the second heel strike's small ICF-2 (0–5°) switches to stair descent
    fired = [d for d in decisions(stream, TH.with_values({Transition.W_SD: 0.0})) if d.fired]
    assert [(d.kind, d.transition) for d in fired] == [(HS, Transition.W_SD)]
    assert [e.kind for e in fired[0].inputs] == [MHF, HS]
