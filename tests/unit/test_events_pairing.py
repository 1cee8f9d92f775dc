"""ICF-2 pairs a heel strike with the MHF of its own swing only (issue 16, item 1).

A seated thigh peak detected as an MHF (a seated foot lighter than the HS release level)
must not be paired with the loading of that foot when the subject stands up: that pairing
gave ICF-2 ≈ 30–45° and a false stair descent after every stand-up.
"""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from exotune.core.events import EventKind, EventStream, OnlineDetector, detect_events
from exotune.core.fsm import OnlineRecognizer, replay
from exotune.core.pipeline import evaluate
from exotune.core.sim import SimulatedTrial, draw_subject, simulate_cohort, simulate_trial
from exotune.core.trial import Trial
from exotune.core.types import (
    ICF2_MAX_MHF_AGE_BOUNDS_S,
    DetectorConfig,
    Mode,
    ThresholdSet,
    Transition,
)

RATE_HZ = 100.0
LOADED_N = 600.0


def swing_then_contact(delay_s: float) -> Trial:
    """A hand-made swing: toe-off at 0.5 s, peak θ = 40° at 0.9 s, heel strike ``delay_s`` later.

    After the peak θ eases down by 3° until the heel strike (θ̇ ≤ 0, no second peak), so the
    one MHF is the peak and ICF-2 ≈ 3° when it is paired.
    """
    t = np.arange(int((0.9 + delay_s + 0.5) * RATE_HZ)) / RATE_HZ
    rise = np.clip((t - 0.5) / 0.4, 0.0, 1.0)
    ease = np.clip((t - 0.9) / delay_s, 0.0, 1.0)
    angle = 5.0 + 35.0 * (1 - np.cos(np.pi * rise)) / 2 - 3.0 * (1 - np.cos(np.pi * ease)) / 2
    grf = np.where((t < 0.5) | (t >= 0.9 + delay_s), LOADED_N, 0.0)
    return Trial(t, angle, grf, metadata={"sample_rate_hz": f"{RATE_HZ:g}"})


def online_events(
    trial: Trial, band: tuple[float, float], config: DetectorConfig
) -> list[tuple[int, int, float]]:
    detector = OnlineDetector(band, config, trial.sample_rate_hz)
    return [
        (k, int(kind), value)
        for k in range(len(trial))
        for kind, value in detector.update(trial.time_s[k], trial.thigh_angle_deg[k], trial.grf[k])
    ]


def both_ways(trial: Trial, max_age_s: float) -> EventStream:
    """Batch events, after checking that the online detector emits exactly the same."""
    band = ThresholdSet.default("ewalk").thr_band_deg
    config = DetectorConfig(grf_reference=LOADED_N, icf2_max_mhf_age_s=max_age_s)
    batch = detect_events(trial, band, config)
    got = online_events(trial, band, config)
    assert [g[:2] for g in got] == list(zip(batch.index.tolist(), batch.kind.tolist(), strict=True))
    np.testing.assert_allclose([g[2] for g in got], batch.value, rtol=0, atol=0, equal_nan=True)
    return batch


def mhf_and_hs(events: EventStream) -> tuple[float, float, float]:
    """(time of the one MHF, time of the one HS after it, ICF-2 of that HS)."""
    mhf_t = events.times(EventKind.MHF)
    assert len(mhf_t) == 1
    hs = events.of_kind(EventKind.HS) & (events.time_s > mhf_t[0])
    assert hs.sum() == 1
    return float(mhf_t[0]), float(events.time_s[hs][0]), float(events.value[hs][0])


@pytest.mark.parametrize(
    ("delay_s", "max_age_s", "paired"),
    [(0.3, 1.0, True), (1.6, 1.0, False), (0.8, 0.5, False), (1.6, 2.0, True)],
)
def test_a_heel_strike_pairs_only_with_an_mhf_at_most_the_bound_old(
    delay_s: float, max_age_s: float, paired: bool
) -> None:
    events = both_ways(swing_then_contact(delay_s), max_age_s)
    mhf_t, hs_t, icf2 = mhf_and_hs(events)
    assert hs_t - mhf_t == pytest.approx(delay_s, abs=0.05)
    if paired:
        assert icf2 == pytest.approx(3.0, abs=0.5)
    else:
        assert np.isnan(icf2)


@settings(max_examples=40, deadline=None)
@given(
    delay_s=st.floats(min_value=0.15, max_value=3.0),
    max_age_s=st.floats(*ICF2_MAX_MHF_AGE_BOUNDS_S),
)
def test_paired_exactly_when_the_mhf_is_young_enough(delay_s: float, max_age_s: float) -> None:
    mhf_t, hs_t, icf2 = mhf_and_hs(both_ways(swing_then_contact(delay_s), max_age_s))
    assert np.isnan(icf2) == (hs_t - mhf_t > max_age_s)


def test_the_bound_is_inclusive_to_the_sample() -> None:
    trial = swing_then_contact(1.2)
    mhf_t, hs_t, _ = mhf_and_hs(both_ways(trial, 2.0))
    age = hs_t - mhf_t
    assert not np.isnan(mhf_and_hs(both_ways(trial, age))[2])  # exactly that old: paired
    assert np.isnan(mhf_and_hs(both_ways(trial, age - 0.5 / RATE_HZ))[2])


def test_the_default_and_the_envelope() -> None:
    assert DetectorConfig().icf2_max_mhf_age_s == 1.0
    low, high = ICF2_MAX_MHF_AGE_BOUNDS_S
    assert low <= 1.0 <= high
    for bad in (low - 0.01, high + 0.01, float("nan")):
        with pytest.raises(ValueError, match="icf2_max_mhf_age_s must lie in"):
            DetectorConfig(icf2_max_mhf_age_s=bad)


# -- the simulated case: a light seat ----------------------------------------------------------


@cache
def light_seat_trial(exo: str, seed: int, rate: float = RATE_HZ) -> SimulatedTrial:
    subject = draw_subject(
        np.random.default_rng(seed), code=f"SIM-{seed:03d}", exo_model=exo, light_seat=True
    )
    return simulate_trial(subject, np.random.default_rng(seed + 1000), sample_rate_hz=rate)


def stand_up_heel_strike(sim: SimulatedTrial, events: EventStream) -> int:
    """Index (in ``events``) of the heel strike detected while standing up, after THR_DOWN."""
    exit_t = events.times(EventKind.THR_DOWN)
    assert len(exit_t) == 1
    first_step = sim.truth.heel_strikes_s[sim.truth.heel_strikes_s > exit_t[0]][0]
    hs = np.flatnonzero(
        events.of_kind(EventKind.HS)
        & (events.time_s > exit_t[0])
        & (events.time_s < first_step - 0.05)
    )
    assert len(hs) == 1, "the light seat's loading is detected as one heel strike"
    return int(hs[0])


CASES = [("ewalk", 1), ("ewalk", 2), ("ewalk", 7), ("autonomyo", 3), ("autonomyo", 4)]


@pytest.mark.parametrize(("exo", "seed"), CASES)
def test_standing_up_from_a_light_seat_is_no_stair_descent(exo: str, seed: int) -> None:
    sim = light_seat_trial(exo, seed)
    th = ThresholdSet.default(exo)
    events = detect_events(sim.trial, th.thr_band_deg, th.detector)
    # The case is there: the seated peak is an MHF, the stand-up's loading a heel strike.
    mhf = events.of_kind(EventKind.MHF)
    seated = mhf & (np.abs(events.time_s - sim.truth.seated_peak_s[0]) < 0.5)  # a flat peak
    assert seated.sum() == 1
    assert events.value[seated][0] > 80.0
    k = stand_up_heel_strike(sim, events)
    assert not np.any(mhf[np.flatnonzero(seated)[0] + 1 : k])  # the seated MHF is the last one
    age = events.time_s[k] - events.time_s[seated][0]
    assert age > 2.0 * th.detector.icf2_max_mhf_age_s

    assert np.isnan(events.value[k])
    report = evaluate([sim.trial], th)
    assert report.overall().correct == report.overall().total == 6
    assert report.trials[0].false_switches == ()

    # Paired with the seated peak, as before, the heel strike would switch out of walk: its
    # ICF-2 lies far above W-SD, and it would confirm the seated peak as its swing's MHF,
    # which the FSM judges first (stair ascent; before swing_confirmed: stair descent).
    old_icf2 = events.value[seated][0] - events.angle_deg[k]
    assert old_icf2 > th[Transition.W_SD] + 10.0
    old_value = events.value.copy()
    old_value[k] = old_icf2
    old = replay(replace(events, value=old_value), th)
    assert (events.index[k], Mode.WALK, Mode.STAIR_ASCENT) in old.switches()


@pytest.mark.parametrize("rate", [100.0, 200.0])
@pytest.mark.parametrize(("exo", "seed"), [("ewalk", 2), ("autonomyo", 3)])
def test_online_detector_equals_batch_on_a_light_seat(exo: str, seed: int, rate: float) -> None:
    sim = light_seat_trial(exo, seed, rate)
    th = ThresholdSet.default(exo)
    batch = detect_events(sim.trial, th.thr_band_deg, th.detector)
    config = DetectorConfig(grf_reference=batch.grf_reference)
    assert detect_events(sim.trial, th.thr_band_deg, config).value.tobytes() == (
        batch.value.tobytes()
    )
    got = online_events(sim.trial, th.thr_band_deg, config)
    assert [g[:2] for g in got] == list(zip(batch.index.tolist(), batch.kind.tolist(), strict=True))
    np.testing.assert_allclose([g[2] for g in got], batch.value, rtol=0, atol=1e-9, equal_nan=True)
    assert np.isnan(batch.value[stand_up_heel_strike(sim, batch)])


# -- a slow sitter with a light seat: the seated peak while the FSM is still in walk ---------------


@cache
def slow_sit_light_seat(exo: str, seed: int) -> tuple[SimulatedTrial, ...]:
    """Two trials of each ``slow_sit`` subject of an 8-subject light-seat outlier cohort."""
    cohort = simulate_cohort(
        8, seed=seed, exo_model=exo, profile="outlier", light_seat=True, n_trials=2
    )
    return tuple(
        sim for subject, sims in cohort if subject.outlier_kind == "slow_sit" for sim in sims
    )


@pytest.mark.parametrize(("exo", "seed"), [("ewalk", 0), ("autonomyo", 1)])
def test_a_seated_peak_is_no_stair_ascent_when_w_s_is_missed(exo: str, seed: int) -> None:
    sims = slow_sit_light_seat(exo, seed)
    assert len(sims) == 4
    th = ThresholdSet.default(exo)
    for sim in sims:
        events = detect_events(sim.trial, th.thr_band_deg, th.detector)
        # The case is there: W-S is missed (the band is crossed below th[W-S]), so the FSM
        # is in walk when the seated peak, far above th[W-SA], is detected as an MHF.
        up = events.value[events.of_kind(EventKind.THR_UP)]
        assert np.all(up < th[Transition.W_S])
        real = dict(sim.truth.real_transitions)
        seated = events.of_kind(EventKind.MHF) & (events.time_s > real[Transition.W_S])
        seated &= events.time_s < real[Transition.S_W]  # the slow approach peaks flat, early
        assert seated.sum() == 1
        assert events.value[seated][0] > th[Transition.W_SA] + 25.0
        # No heel strike pairs with it, so the FSM never judges it: no stair ascent at all
        # outside the stairs, and every switch is one the labels expect.
        report = evaluate([sim.trial], th)
        assert report.trials[0].false_switches == ()
        counts = report.trials[0].counts()
        assert counts[Transition.W_SA].correct == counts[Transition.SA_W].correct == 1
        first_sa = min(k for k, _, b in replay(events, th).switches() if b is Mode.STAIR_ASCENT)
        assert sim.trial.time_s[first_sa] > real[Transition.S_W]


@pytest.mark.parametrize(("exo", "seed", "rate"), [("ewalk", 0, 100.0), ("autonomyo", 1, 200.0)])
def test_online_recognizer_equals_replay_for_a_slow_sitter_with_a_light_seat(
    exo: str, seed: int, rate: float
) -> None:
    subject = next(
        s
        for s, _ in simulate_cohort(
            8, seed=seed, exo_model=exo, profile="outlier", light_seat=True, n_trials=0
        )
        if s.outlier_kind == "slow_sit"
    )
    sim = simulate_trial(subject, np.random.default_rng(seed + 50), sample_rate_hz=rate)
    base = ThresholdSet.default(exo)
    batch = detect_events(sim.trial, base.thr_band_deg, base.detector)
    th = replace(base, detector=DetectorConfig(grf_reference=batch.grf_reference))
    recognizer = OnlineRecognizer(th, rate)
    t = sim.trial
    modes = [
        recognizer.step(a, b, c).code
        for a, b, c in zip(t.time_s, t.thigh_angle_deg, t.grf, strict=True)
    ]
    expected = replay(batch, th)
    assert modes == expected.mode_per_sample().tolist()
    assert len(expected.switches()) == 4  # the stairs only: W-S and S-W are missed
