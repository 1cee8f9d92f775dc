"""Accuracy (paper eq. 10) against hand-built ground truth: early, late, missed, doubles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from exotune.core.accuracy import (
    AccuracyConfig,
    lost_detections,
    match_transitions,
    pool,
    report_dict,
)
from exotune.core.events import EventKind
from exotune.core.fsm import Timeline
from exotune.core.trial import Trial
from exotune.core.types import Mode, Transition
from factories import event_stream, no_events

FS = 100.0
N = 2000  # 20 s
W, S, SA = Mode.WALK.code, Mode.SIT.code, Mode.STAIR_ASCENT.code


def trial_with_gt(changes: list[tuple[float, Mode]]) -> Trial:
    t = np.arange(N) / FS
    mode = np.full(N, W, dtype=np.int8)
    for t0, m in changes:
        mode[t >= t0] = m.code
    return Trial(t, np.zeros(N), np.ones(N), mode=mode, metadata={"sample_rate_hz": "100"})


def timeline(switches: list[tuple[float, Mode]]) -> Timeline:
    modes = [W] + [m.code for _, m in switches]
    idx = [round(t * FS) for t, _ in switches]
    return Timeline(np.asarray(idx, dtype=np.int64), np.asarray(modes, dtype=np.int8), N)


NO_EVENTS = no_events(N)
CFG = AccuracyConfig(early_s=1.0, window_s=1.2)


@pytest.mark.parametrize(
    ("switch_at", "detected"),
    [
        (5.0, True),  # exactly at the label
        (4.0, True),  # 1.0 s early: the edge of the early allowance
        (3.9, False),  # too early
        (6.2, True),  # late by exactly one gait cycle
        (6.3, False),  # later than one step
    ],
)
def test_window_edges(switch_at: float, detected: bool) -> None:
    trial = trial_with_gt([(5.0, Mode.SIT), (12.0, Mode.WALK)])
    acc = match_transitions(trial, NO_EVENTS, timeline([(switch_at, Mode.SIT)]), CFG)
    d = acc.detections[0]
    assert d.transition is Transition.W_S
    assert d.detected is detected
    if detected:
        assert d.delay_s == pytest.approx(switch_at - 5.0)
    else:
        assert d.delay_s is None
        assert len(acc.false_switches) == 1


def test_missed_when_fsm_never_switches() -> None:
    trial = trial_with_gt([(5.0, Mode.STAIR_ASCENT), (10.0, Mode.WALK)])
    acc = match_transitions(trial, NO_EVENTS, timeline([]), CFG)
    counts = acc.counts()
    assert counts[Transition.W_SA].total == 1
    assert counts[Transition.W_SA].correct == 0
    assert counts[Transition.SA_W].correct == 0
    assert math.isnan(counts[Transition.W_S].accuracy)


def test_wrong_target_is_not_a_detection() -> None:
    trial = trial_with_gt([(5.0, Mode.STAIR_ASCENT), (10.0, Mode.WALK)])
    acc = match_transitions(trial, NO_EVENTS, timeline([(5.2, Mode.SIT), (10.1, Mode.WALK)]), CFG)
    assert [d.detected for d in acc.detections] == [False, False]
    assert len(acc.false_switches) == 2


def test_double_detection_counts_once_and_reports_the_extra_switches() -> None:
    trial = trial_with_gt([(5.0, Mode.STAIR_ASCENT), (15.0, Mode.WALK)])
    tl = timeline([(5.2, Mode.STAIR_ASCENT), (5.5, Mode.WALK), (5.9, Mode.STAIR_ASCENT)])
    acc = match_transitions(trial, NO_EVENTS, tl, CFG)
    w_sa = [d for d in acc.detections if d.transition is Transition.W_SA]
    assert len(w_sa) == 1
    assert w_sa[0].detected
    assert w_sa[0].detected_time_s == pytest.approx(5.2)
    assert len(acc.false_switches) == 2


def test_one_switch_serves_one_transition_only() -> None:
    # Two W-S within one window (sit, stand, sit quickly); one FSM switch.
    trial = trial_with_gt([(5.0, Mode.SIT), (5.5, Mode.WALK), (6.0, Mode.SIT)])
    acc = match_transitions(trial, NO_EVENTS, timeline([(5.7, Mode.SIT)]), CFG)
    w_s = [d for d in acc.detections if d.transition is Transition.W_S]
    assert [d.detected for d in w_s] == [True, False]


def test_unlabelled_gap_bridges_modes() -> None:
    trial = trial_with_gt([(5.0, Mode.SIT)])
    assert trial.mode is not None
    mode = trial.mode.copy()
    mode[400:500] = -1  # unlabelled 4-5 s, then sit
    trial = Trial(trial.time_s, trial.thigh_angle_deg, trial.grf, mode=mode)
    acc = match_transitions(trial, NO_EVENTS, timeline([(5.1, Mode.SIT)]), CFG)
    assert [(d.transition, d.detected) for d in acc.detections] == [(Transition.W_S, True)]


def test_pooled_report_and_json_shape() -> None:
    trial = trial_with_gt([(5.0, Mode.SIT), (12.0, Mode.WALK)])
    a = match_transitions(trial, NO_EVENTS, timeline([(5.3, Mode.SIT), (12.1, Mode.WALK)]), CFG)
    b = match_transitions(trial, NO_EVENTS, timeline([(5.3, Mode.SIT)]), CFG)
    report = pool([a, b])
    assert report.counts()[Transition.W_S].accuracy == 100.0
    assert report.counts()[Transition.S_W].accuracy == 50.0
    assert report.overall().correct == 3
    assert report.overall().total == 4
    data = report_dict(report)
    assert data["overall"] == {"correct": 3, "total": 4, "accuracy": 75.0}
    transitions = data["transitions"]
    assert isinstance(transitions, dict)
    assert transitions["W-SA"] == {"correct": 0, "total": 0, "accuracy": None}
    trials = data["trials"]
    assert isinstance(trials, list)
    assert trials[1]["detections"][1]["detected"] is False


def test_window_defaults_to_median_heel_strike_interval() -> None:
    hs_times = np.arange(1.0, 10.0, 1.1)
    index = np.round(hs_times * FS).astype(np.int64)
    ev = event_stream(index, EventKind.HS, 2.0, n_samples=N, time_s=hs_times)
    trial = trial_with_gt([(5.0, Mode.SIT)])
    acc = match_transitions(trial, ev, timeline([(6.05, Mode.SIT)]), AccuracyConfig())
    assert acc.window_s == pytest.approx(1.1)
    assert acc.detections[0].detected
    late = match_transitions(trial, ev, timeline([(6.15, Mode.SIT)]), AccuracyConfig())
    assert not late.detections[0].detected


# --- What the user feels: false switches, wrong-mode time, confusion, delays ---------------


def _slow_confusion(trial: Trial, tl: Timeline) -> np.ndarray:
    """Per-sample reference: walk every sample, find the FSM mode by scanning the switches."""
    assert trial.mode is not None
    out = np.zeros((4, 4))
    switches = list(zip(tl.switch_index.tolist(), tl.modes[1:].tolist(), strict=True))
    for k, g in enumerate(trial.mode.tolist()):
        f = int(tl.modes[0])
        for at, m in switches:
            if at <= k:
                f = m
        if g >= 0:
            out[g, f] += 1.0 / FS
    return out


def test_wrong_mode_time_and_confusion_match_a_per_sample_count() -> None:
    trial = trial_with_gt([(5.0, Mode.STAIR_ASCENT), (12.0, Mode.WALK)])
    assert trial.mode is not None
    mode = trial.mode.copy()
    mode[1500:1600] = -1  # 15-16 s unlabelled: counts nowhere
    trial = Trial(
        trial.time_s,
        trial.thigh_angle_deg,
        trial.grf,
        mode=mode,
        metadata={"sample_rate_hz": "100"},
    )
    # Late into SA (0.5 s), a flicker to walk mid-stair (0.3 s), late back (0.8 s), a false SA.
    tl = timeline(
        [
            (5.5, Mode.STAIR_ASCENT),
            (8.0, Mode.WALK),
            (8.3, Mode.STAIR_ASCENT),
            (12.8, Mode.WALK),
            (17.0, Mode.STAIR_ASCENT),
            (17.4, Mode.WALK),
        ]
    )
    acc = match_transitions(trial, NO_EVENTS, tl, CFG)
    np.testing.assert_allclose(acc.confusion, _slow_confusion(trial, tl), atol=1e-9)
    assert acc.labelled_s == pytest.approx(19.0)
    # SA labelled 7 s: 0.5 + 0.3 in walk; walk labelled 12 s: 0.8 + 0.4 in SA.
    assert acc.wrong_mode_s == pytest.approx(0.5 + 0.3 + 0.8 + 0.4)
    report = pool([acc])
    by_mode = report.wrong_mode_by_mode()
    assert by_mode[Mode.STAIR_ASCENT] == pytest.approx((0.8, 7.0))
    assert by_mode[Mode.WALK] == pytest.approx((1.2, 12.0))
    assert by_mode[Mode.SIT] == (0.0, 0.0)
    # The flicker (walk, back to SA) and the false SA episode: 4 false switches.
    assert report.n_false_switches == 4
    assert report.false_switches_per_min == pytest.approx(4 / (19.0 / 60.0))
    assert report.false_switches_by_change() == {
        (Mode.WALK, Mode.STAIR_ASCENT): 2,
        (Mode.STAIR_ASCENT, Mode.WALK): 2,
    }
    np.testing.assert_allclose(report.delays_s(), [0.5, 0.8])
    feel = report_dict(report)
    assert feel["false_switches"] == {
        "count": 4,
        "per_min": pytest.approx(4 / (19.0 / 60.0)),
        "by_change": [
            {"from": "walk", "to": "stair_ascent", "count": 2},
            {"from": "stair_ascent", "to": "walk", "count": 2},
        ],
    }
    wrong = feel["wrong_mode"]
    assert isinstance(wrong, dict)
    assert wrong["s"] == pytest.approx(2.0)
    assert wrong["pct"] == pytest.approx(100 * 2.0 / 19.0)
    assert wrong["by_mode"]["sit"] == {"s": 0.0, "labelled_s": 0.0, "pct": None}
    assert feel["delays_s"] == {
        "n": 2,
        "median": pytest.approx(0.65),
        "p90": pytest.approx(0.77),
        "max": pytest.approx(0.8),
    }
    confusion = feel["confusion_s"]
    assert isinstance(confusion, dict)
    assert confusion["modes"] == ["walk", "sit", "stair_ascent", "stair_descent"]
    assert confusion["rows"][2][0] == pytest.approx(0.8)


def test_a_perfect_fsm_feels_nothing_but_its_delays() -> None:
    trial = trial_with_gt([(5.0, Mode.SIT), (12.0, Mode.WALK)])
    report = pool(
        [match_transitions(trial, NO_EVENTS, timeline([(5.0, Mode.SIT), (12.0, Mode.WALK)]), CFG)]
    )
    assert report.n_false_switches == 0
    assert report.false_switches_per_min == 0.0
    assert report.wrong_mode_s == pytest.approx(0.0)
    np.testing.assert_allclose(report.delays_s(), [0.0, 0.0])


def test_an_empty_report_has_no_rates() -> None:
    report = pool([])
    assert math.isnan(report.false_switches_per_min)
    data = report_dict(report)
    assert data["false_switches"] == {"count": 0, "per_min": None, "by_change": []}
    assert data["delays_s"] == {"n": 0, "median": None, "p90": None, "max": None}


def test_late_strides_scales_the_window() -> None:
    hs_times = np.arange(1.0, 10.0, 1.1)
    index = np.round(hs_times * FS).astype(np.int64)
    ev = event_stream(index, EventKind.HS, 2.0, n_samples=N, time_s=hs_times)
    trial = trial_with_gt([(5.0, Mode.SIT)])
    two = AccuracyConfig(late_strides=2.0)
    acc = match_transitions(trial, ev, timeline([(7.15, Mode.SIT)]), two)
    assert acc.window_s == pytest.approx(2.2)
    assert acc.detections[0].detected
    assert (
        not match_transitions(trial, ev, timeline([(7.15, Mode.SIT)]), AccuracyConfig())
        .detections[0]
        .detected
    )


@pytest.mark.parametrize(
    "kwargs",
    [
        {"early_s": -0.1},
        {"early_s": math.nan},
        {"late_strides": 0.0},
        {"window_s": 0.0},
        {"window_s": math.inf},
    ],
)
def test_a_bad_window_is_refused(kwargs: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="must be a finite number"):
        AccuracyConfig(**kwargs)


def test_lost_detections_counts_what_the_second_report_misses() -> None:
    trial = trial_with_gt([(5.0, Mode.SIT), (12.0, Mode.WALK)])
    both = pool(
        [match_transitions(trial, NO_EVENTS, timeline([(5.3, Mode.SIT), (12.1, Mode.WALK)]), CFG)]
    )
    one = pool([match_transitions(trial, NO_EVENTS, timeline([(5.3, Mode.SIT)]), CFG)])
    assert lost_detections(both, one) == 1
    assert lost_detections(one, both) == 0
    other = pool(
        [
            match_transitions(
                trial_with_gt([(6.0, Mode.SIT), (12.0, Mode.WALK)]), NO_EVENTS, timeline([]), CFG
            )
        ]
    )
    with pytest.raises(ValueError, match="not of the same trials"):
        lost_detections(both, other)
