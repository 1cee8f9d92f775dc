"""Detectors on simulated trials with known event times, at 100/200/500 Hz, plus properties."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exotune.core.events import EventKind, EventStream, detect_events
from exotune.core.fsm import OnlineRecognizer, replay
from exotune.core.sim import SimulatedTrial, draw_subject, simulate_trial
from exotune.core.trial import Trial
from exotune.core.types import ICF2_MAX_MHF_AGE_BOUNDS_S, DetectorConfig, ThresholdSet

TOLERANCE_S = 0.020
RATES = (100.0, 200.0, 500.0)


@cache
def simulated(exo: str, seed: int, rate: float, profile: str = "typical") -> SimulatedTrial:
    rng = np.random.default_rng(seed)
    subject = draw_subject(rng, code=f"SIM-{seed:03d}", exo_model=exo, profile=profile)
    return simulate_trial(subject, np.random.default_rng(seed + 1000), sample_rate_hz=rate)


def noise_sd(sim: SimulatedTrial) -> float:
    return float(sim.trial.metadata.get("angle_noise_sd_deg", 0.3))


def detect(sim: SimulatedTrial) -> EventStream:
    th = ThresholdSet.default(sim.trial.exo_model)
    return detect_events(sim.trial, th.thr_band_deg, th.detector)


def assert_matches(
    found: np.ndarray,
    truth: np.ndarray,
    what: str,
    *,
    share: float = 1.0,
    worst_s: float = TOLERANCE_S,
) -> None:
    """Each true event found, none spurious; ``share`` within 20 ms, all within ``worst_s``."""
    found = np.asarray(found)
    truth = np.asarray(truth)
    assert len(found) == len(truth), f"{what}: found {len(found)}, expected {len(truth)}"
    errors = np.abs(found - truth)
    assert errors.max(initial=0.0) <= worst_s + 1e-9, f"{what}: worst error {errors.max():.4f}s"
    within = np.mean(errors <= TOLERANCE_S + 1e-9) if len(errors) else 1.0
    assert within >= share, f"{what}: only {within:.0%} within 20 ms"


@pytest.mark.parametrize("rate", RATES)
@pytest.mark.parametrize(("exo", "seed"), [("ewalk", 1), ("ewalk", 2), ("autonomyo", 3)])
def test_every_event_found_within_20_ms_and_nothing_spurious(
    exo: str, seed: int, rate: float
) -> None:
    sim = simulated(exo, seed, rate)
    ev = detect(sim)
    truth = sim.truth
    assert_matches(ev.times(EventKind.HS), truth.heel_strikes_s, "HS")
    # MHF: the peak of a flat swing maximum is ill-defined in time (θ within 0.1° of the peak
    # for ±30 ms); its *value* is what the FSM uses. So: every MHF found, none spurious, 90 %
    # within 20 ms, all within 30 ms, and θ at detection within 0.5° of the true peak angle.
    assert_matches(ev.times(EventKind.MHF), truth.mhf_s, "MHF", share=0.9, worst_s=0.030)
    icf1 = ev.value[ev.of_kind(EventKind.MHF)]
    assert np.abs(icf1 - np.asarray(truth.mhf_angle_deg)).max() < 0.5 + 3 * noise_sd(sim)
    assert_matches(ev.times(EventKind.THR_UP), truth.thr_up_s, "THR_UP")
    assert_matches(ev.times(EventKind.THR_DOWN), truth.thr_down_s, "THR_DOWN")


@pytest.mark.parametrize(("exo", "seed"), [("ewalk", 1), ("autonomyo", 3)])
def test_same_events_at_every_rate(exo: str, seed: int) -> None:
    streams = {rate: detect(simulated(exo, seed, rate)) for rate in RATES}
    base = streams[100.0]
    for rate in RATES[1:]:
        other = streams[rate]
        assert list(other.kind) == list(base.kind)
        diff = np.abs(other.time_s - base.time_s)
        is_mhf = base.of_kind(EventKind.MHF)
        assert diff[~is_mhf].max() <= TOLERANCE_S + 1e-9
        assert diff[is_mhf].max() <= 0.030 + 1e-9
        assert np.median(diff) <= 0.005 + 1e-9
        mhf = base.of_kind(EventKind.MHF)
        assert np.abs(other.value[mhf] - base.value[mhf]).max() < 1.0  # ICF-1, deg


@pytest.mark.parametrize("rate", RATES)
def test_online_twin_gives_the_identical_timeline(rate: float) -> None:
    sim = simulated("ewalk", 2, rate)
    ev = detect(sim)
    base = ThresholdSet.default("ewalk")
    th = replace(base, detector=DetectorConfig(grf_reference=ev.grf_reference))
    rec = OnlineRecognizer(th, rate)
    t = sim.trial
    modes = np.fromiter(
        (
            rec.step(a, b, c).code
            for a, b, c in zip(t.time_s, t.thigh_angle_deg, t.grf, strict=True)
        ),
        dtype=np.int8,
        count=len(t),
    )
    expected = replay(ev, base).mode_per_sample()
    assert np.array_equal(modes, expected)
    assert len(replay(ev, base).switches()) >= 6


def _shifted(
    trial: Trial, *, dt: float = 0.0, grf_gain: float = 1.0, noise: np.ndarray | None = None
) -> Trial:
    angle = trial.thigh_angle_deg if noise is None else trial.thigh_angle_deg + noise
    return Trial(
        trial.time_s + dt,
        angle,
        trial.grf * grf_gain,
        mode=trial.mode,
        metadata=trial.metadata,
        name=trial.name,
    )


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    dt=st.floats(min_value=-100.0, max_value=1000.0), gain=st.floats(min_value=1e-3, max_value=1e3)
)
def test_time_offset_and_grf_unit_do_not_change_events(dt: float, gain: float) -> None:
    sim = simulated("ewalk", 1, 100.0)
    base = detect(sim)
    th = ThresholdSet.default("ewalk")
    moved = detect_events(_shifted(sim.trial, dt=dt, grf_gain=gain), th.thr_band_deg)
    assert np.array_equal(moved.index, base.index)
    assert np.array_equal(moved.kind, base.kind)
    assert np.allclose(moved.time_s, base.time_s + dt, atol=1e-9)
    assert np.allclose(moved.value, base.value, equal_nan=True)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), sd=st.floats(min_value=0.0, max_value=0.3))
def test_extra_sensor_noise_creates_no_spurious_events(seed: int, sd: float) -> None:
    sim = simulated("ewalk", 2, 200.0)
    noise = np.random.default_rng(seed).normal(0.0, sd, len(sim.trial))
    th = ThresholdSet.default("ewalk")
    ev = detect_events(_shifted(sim.trial, noise=noise), th.thr_band_deg)
    for kind, truth in (
        (EventKind.HS, sim.truth.heel_strikes_s),
        (EventKind.MHF, sim.truth.mhf_s),
        (EventKind.THR_UP, sim.truth.thr_up_s),
        (EventKind.THR_DOWN, sim.truth.thr_down_s),
    ):
        assert len(ev.times(kind)) == len(truth), kind.name


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_events_are_time_ordered_and_causal(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 3000
    trial = Trial(
        np.arange(n) / 100.0,
        np.cumsum(rng.normal(0, 1.5, n)).clip(-80, 170),
        np.abs(rng.normal(300, 300, n)),
        metadata={"sample_rate_hz": "100"},
    )
    th = ThresholdSet.default("autonomyo")
    ev = detect_events(trial, th.thr_band_deg)
    assert np.all(np.diff(ev.index) >= 0)
    same = np.diff(ev.index) == 0
    assert np.all(np.diff(ev.kind.astype(int))[same] > 0)
    # Causal: cutting the trial never changes the events before the cut.
    cut = n // 2
    head = Trial(
        trial.time_s[:cut], trial.thigh_angle_deg[:cut], trial.grf[:cut], metadata=trial.metadata
    )
    cfg = DetectorConfig(grf_reference=ev.grf_reference)
    ev_full = detect_events(trial, th.thr_band_deg, cfg)
    ev_head = detect_events(head, th.thr_band_deg, cfg)
    keep = ev_full.index < cut
    assert np.array_equal(ev_full.index[keep], ev_head.index)
    assert np.array_equal(ev_full.kind[keep], ev_head.kind)


@pytest.mark.parametrize("with_velocity", [False, True])
@pytest.mark.parametrize(("exo", "seed", "rate"), [("ewalk", 2, 100.0), ("autonomyo", 3, 200.0)])
def test_online_detector_emits_the_batch_events_one_by_one(
    exo: str, seed: int, rate: float, with_velocity: bool
) -> None:
    from exotune.core.events import OnlineDetector
    from exotune.core.signals import thigh_velocity

    sim = simulated(exo, seed, rate)
    t = sim.trial
    th = ThresholdSet.default(exo)
    if with_velocity:  # a device that sends its own velocity column
        v = thigh_velocity(t.thigh_angle_deg, rate, 8.0) + 0.5
        t = Trial(
            t.time_s,
            t.thigh_angle_deg,
            t.grf,
            mode=t.mode,
            thigh_velocity_deg_s=v,
            metadata=t.metadata,
            name=t.name,
        )
    batch = detect_events(t, th.thr_band_deg)
    cfg = DetectorConfig(grf_reference=batch.grf_reference)
    online = OnlineDetector(th.thr_band_deg, cfg, rate)
    got: list[tuple[int, int, float]] = []
    velocity = t.thigh_velocity_deg_s
    for k in range(len(t)):
        v_k = None if velocity is None else float(velocity[k])
        for kind, value in online.update(t.time_s[k], t.thigh_angle_deg[k], t.grf[k], v_k):
            got.append((k, int(kind), value))
    assert len(got) == len(batch) > 50
    assert [g[0] for g in got] == batch.index.tolist()
    assert [g[1] for g in got] == batch.kind.tolist()
    np.testing.assert_allclose([g[2] for g in got], batch.value, rtol=0, atol=1e-9, equal_nan=True)


def _online_events(
    trial: Trial, thr_band_deg: tuple[float, float], config: DetectorConfig, rate: float
) -> list[tuple[int, int, float]]:
    """(sample, kind, value) of every event the online detector emits, fed sample by sample."""
    from exotune.core.events import OnlineDetector

    online = OnlineDetector(thr_band_deg, config, rate)
    velocity = trial.thigh_velocity_deg_s
    got: list[tuple[int, int, float]] = []
    for k in range(len(trial)):
        v_k = None if velocity is None else float(velocity[k])
        for kind, value in online.update(
            trial.time_s[k], trial.thigh_angle_deg[k], trial.grf[k], v_k
        ):
            got.append((k, int(kind), value))
    return got


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    rate=st.sampled_from(RATES),
    exo=st.sampled_from(["ewalk", "autonomyo"]),
    with_velocity=st.booleans(),
    max_age_s=st.floats(*ICF2_MAX_MHF_AGE_BOUNDS_S),
)
def test_online_detector_equals_batch_detection_on_random_signals(
    seed: int, rate: float, exo: str, with_velocity: bool, max_age_s: float
) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 1500))
    t = np.arange(n) / rate
    cadence_hz = rng.uniform(0.3, 1.5)
    phase = 2 * np.pi * cadence_hz * t + rng.uniform(0, 2 * np.pi)
    angle = (
        rng.uniform(0, 80)
        + rng.uniform(5, 50) * np.sin(phase)
        + np.cumsum(rng.normal(0, rng.uniform(0, 0.5), n))
    ).clip(-80, 170)
    grf = np.where(np.cos(phase) > rng.uniform(-0.5, 0.5), 600.0, 20.0) + rng.normal(0, 40, n)
    velocity = rng.normal(0, 100, n).cumsum() * 0.05 if with_velocity else None
    trial = Trial(t, angle, np.abs(grf), thigh_velocity_deg_s=velocity)
    th = ThresholdSet.default(exo)
    config = DetectorConfig(
        grf_reference=float(rng.uniform(100, 800)), icf2_max_mhf_age_s=max_age_s
    )
    batch = detect_events(trial, th.thr_band_deg, config)
    got = _online_events(trial, th.thr_band_deg, config, rate)
    assert [g[0] for g in got] == batch.index.tolist()
    assert [g[1] for g in got] == batch.kind.tolist()
    np.testing.assert_allclose([g[2] for g in got], batch.value, rtol=0, atol=1e-9, equal_nan=True)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**31 - 1),
    rate=st.sampled_from(RATES),
    exo=st.sampled_from(["ewalk", "autonomyo"]),
    max_age_s=st.floats(*ICF2_MAX_MHF_AGE_BOUNDS_S),
    offsets=st.lists(st.floats(-15.0, 15.0), min_size=6, max_size=6),
)
def test_online_recognizer_equals_the_replay_on_random_signals(
    seed: int, rate: float, exo: str, max_age_s: float, offsets: list[float]
) -> None:
    """The FSM judges each MHF at its swing's heel strike in both, whatever the thresholds."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 1500))
    t = np.arange(n) / rate
    phase = 2 * np.pi * rng.uniform(0.3, 1.5) * t + rng.uniform(0, 2 * np.pi)
    angle = (rng.uniform(0, 80) + rng.uniform(5, 50) * np.sin(phase)).clip(-80, 170)
    grf = np.where(np.cos(phase) > rng.uniform(-0.5, 0.5), 600.0, 20.0) + rng.normal(0, 40, n)
    trial = Trial(t, angle + rng.normal(0, 0.3, n), np.abs(grf))
    base = ThresholdSet.default(exo)
    config = DetectorConfig(grf_reference=300.0, icf2_max_mhf_age_s=max_age_s)
    th = replace(
        base.with_values(
            {k: v + o for (k, v), o in zip(base.as_dict().items(), offsets, strict=True)}
        ),
        detector=config,
    )
    recognizer = OnlineRecognizer(th, rate)
    modes = [
        recognizer.step(a, b, c).code
        for a, b, c in zip(t, trial.thigh_angle_deg, trial.grf, strict=True)
    ]
    expected = replay(detect_events(trial, th.thr_band_deg, config), th).mode_per_sample()
    assert modes == expected.tolist()
