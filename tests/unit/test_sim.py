"""The gait simulator: determinism, protocol, rate independence and truth consistency."""

from __future__ import annotations

from dataclasses import replace
from functools import cache

import numpy as np
import pytest

from exotune.core.sim import (
    OUTLIER_KINDS,
    SimulatedTrial,
    SubjectParams,
    draw_subject,
    simulate_cohort,
    simulate_subject,
    simulate_trial,
)
from exotune.core.sim.subject import LIGHT_SEAT_GRF_BW
from exotune.core.sim.templates import STANCE_FRACTION, stride_templates
from exotune.core.trial import gt_transitions
from exotune.core.types import (
    THR_BAND_DEG,
    TRANSITIONS,
    DetectorConfig,
    Mode,
    ThresholdSet,
    Transition,
)

EXOS = ("ewalk", "autonomyo")


@cache
def subject(exo: str, seed: int, kind: str | None = None) -> SubjectParams:
    profile = "typical" if kind is None else "outlier"
    rng = np.random.default_rng(seed)
    return draw_subject(
        rng, code=f"SIM-{seed:03d}", exo_model=exo, profile=profile, outlier_kind=kind
    )


@cache
def trial(exo: str, seed: int, kind: str | None = None, rate: float = 100.0) -> SimulatedTrial:
    return simulate_trial(
        subject(exo, seed, kind), np.random.default_rng(seed + 500), sample_rate_hz=rate
    )


@cache
def typical_trials(exo: str) -> tuple[SimulatedTrial, ...]:
    cohort = simulate_cohort(6, seed=11, exo_model=exo, profile="typical", n_trials=2)
    return tuple(t for _, trials in cohort for t in trials)


def noise_free(s: SubjectParams) -> SubjectParams:
    return replace(s, angle_noise_sd_deg=0.0, grf_noise_sd_n=0.0)


# -- determinism -----------------------------------------------------------------------------


def test_same_seed_gives_identical_trials_and_different_seeds_differ() -> None:
    a = simulate_cohort(2, seed=5, exo_model="ewalk", profile="mixed", n_trials=2)
    b = simulate_cohort(2, seed=5, exo_model="ewalk", profile="mixed", n_trials=2)
    c = simulate_cohort(2, seed=6, exo_model="ewalk", profile="mixed", n_trials=2)
    for (sa, ta), (sb, tb) in zip(a, b, strict=True):
        assert sa == sb
        for x, y in zip(ta, tb, strict=True):
            for name in ("time_s", "thigh_angle_deg", "grf", "mode"):
                assert np.array_equal(getattr(x.trial, name), getattr(y.trial, name)), name
            assert x.truth.real_transitions == y.truth.real_transitions
    assert a[0][0] != c[0][0]
    assert len(a[0][1][0].trial) != len(c[0][1][0].trial) or not np.array_equal(
        a[0][1][0].trial.thigh_angle_deg, c[0][1][0].trial.thigh_angle_deg
    )


def test_trials_of_one_subject_differ() -> None:
    trials = simulate_subject(subject("ewalk", 1), np.random.default_rng(0), n_trials=2)
    assert [t.trial.name for t in trials] == ["SIM-001/trial-01", "SIM-001/trial-02"]
    assert trials[0].truth.real_transitions != trials[1].truth.real_transitions


def test_cohort_codes_profiles_and_outlier_kinds() -> None:
    cohort = simulate_cohort(8, seed=3, exo_model="autonomyo", profile="mixed", n_trials=1)
    assert [s.code for s, _ in cohort] == [f"SIM-{i:03d}" for i in range(1, 9)]
    assert [s.profile for s, _ in cohort] == ["typical", "outlier"] * 4
    kinds = [s.outlier_kind for s, _ in cohort if s.profile == "outlier"]
    assert sorted(kinds) == sorted(OUTLIER_KINDS)  # dealt in turn: four outliers, four kinds
    assert all(s.outlier_kind is None for s, _ in cohort if s.profile == "typical")
    assert all(s.exo_model == "autonomyo" for s, _ in cohort)


def test_invalid_arguments_are_refused() -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="exoskeleton"):
        draw_subject(rng, code="X", exo_model="hal")
    with pytest.raises(ValueError, match="outlier_kind"):
        draw_subject(rng, code="X", exo_model="ewalk", outlier_kind="slow_sit")
    with pytest.raises(ValueError, match="outlier_kind"):
        draw_subject(rng, code="X", exo_model="ewalk", profile="outlier", outlier_kind="tired")
    with pytest.raises(ValueError, match="profile"):
        simulate_cohort(1, seed=0, exo_model="ewalk", profile="odd")
    with pytest.raises(ValueError, match="sample_rate_hz"):
        simulate_trial(subject("ewalk", 1), rng, sample_rate_hz=0.0)


# -- the trial and its protocol --------------------------------------------------------------


@pytest.mark.parametrize("exo", EXOS)
def test_trial_arrays_metadata_and_ranges(exo: str) -> None:
    sim = trial(exo, 2, "misaligned")
    t = sim.trial
    n = len(t)
    assert np.array_equal(t.time_s, np.arange(n) / 100.0)
    assert t.mode is not None
    assert t.mode.dtype == np.int8
    assert set(np.unique(t.mode)) == {m.code for m in Mode}  # every sample labelled
    assert t.thigh_velocity_deg_s is None
    assert t.fsm_mode is None
    assert np.all(np.isfinite(t.thigh_angle_deg))
    assert np.all(np.isfinite(t.grf))
    assert t.thigh_angle_deg.min() >= -90.0
    assert t.thigh_angle_deg.max() <= 180.0
    assert t.grf.min() >= 0.0
    assert t.name == "SIM-002/trial-01"
    assert dict(t.metadata) == {
        "subject": "SIM-002",
        "exo_model": exo,
        "sample_rate_hz": "100",
        "leg": "right",
        "source": "simulated",
        "profile": "outlier",
        "outlier_kind": "misaligned",
    }
    assert t.sample_rate_hz == 100.0
    assert t.exo_model == exo


@pytest.mark.parametrize("exo", EXOS)
def test_each_transition_once_in_protocol_order_and_labelled_after_a_delay(exo: str) -> None:
    for sim in typical_trials(exo):
        truth, t = sim.truth, sim.trial
        assert [tr for tr, _ in truth.real_transitions] == list(TRANSITIONS)
        real = np.array([x for _, x in truth.real_transitions])
        labels = np.array(truth.label_times_s)
        assert np.all(np.diff(real) > 0)
        assert np.all(labels - real >= 0.05 - 1e-12)
        assert np.all(labels - real < 1.0)
        assert t.mode is not None
        gt = gt_transitions(t.mode, t.time_s)
        assert [g.transition for g in gt] == list(TRANSITIONS)
        # The label changes at the first sample at or after real moment + delay.
        dt = 1.0 / t.sample_rate_hz
        for g, label in zip(gt, labels, strict=True):
            assert label <= g.time_s + 1e-9 < label + dt
        assert [m for m, _, _ in truth.segments] == [
            Mode.WALK, Mode.SIT, Mode.WALK, Mode.STAIR_ASCENT,
            Mode.WALK, Mode.STAIR_DESCENT, Mode.WALK,
        ]  # fmt: skip
        assert truth.segments[0][1] == 0.0
        assert truth.segments[-1][2] == pytest.approx(t.duration_s, abs=0.011)


@pytest.mark.parametrize("exo", EXOS)
def test_stair_segments_have_seven_or_eight_strides_and_walks_five_to_nine(exo: str) -> None:
    for sim in typical_trials(exo):
        modes = np.array([m.value for m in sim.truth.mhf_modes])
        assert 7 <= np.sum(modes == "stair_ascent") <= 8
        assert 7 <= np.sum(modes == "stair_descent") <= 8
        assert 4 * 5 <= np.sum(modes == "walk") <= 4 * 9 + 3  # + up to 3 pre-sit shuffles


# -- continuous time ---------------------------------------------------------------------------


@pytest.mark.parametrize("kind", [None, "slow_sit", "misaligned"])
def test_noise_free_signal_is_the_same_function_of_time_at_every_rate(kind: str | None) -> None:
    s = noise_free(subject("ewalk", 4, kind))
    sims = {
        r: simulate_trial(s, np.random.default_rng(9), sample_rate_hz=r)
        for r in (100.0, 200.0, 500.0)
    }
    base = sims[100.0].trial
    for rate, step in ((200.0, 2), (500.0, 5)):
        other = sims[rate].trial
        assert other.metadata["sample_rate_hz"] == f"{rate:g}"
        assert np.array_equal(other.time_s[::step][: len(base)], base.time_s)
        assert np.allclose(
            other.thigh_angle_deg[::step][: len(base)], base.thigh_angle_deg, atol=1e-9
        )
        assert np.allclose(other.grf[::step][: len(base)], base.grf, atol=1e-9)
        assert other.mode is not None
        assert base.mode is not None
        assert np.array_equal(other.mode[::step][: len(base)], base.mode)
        assert sims[rate].truth.real_transitions == sims[100.0].truth.real_transitions
        assert np.array_equal(sims[rate].truth.mhf_s, sims[100.0].truth.mhf_s)


def test_noise_free_trial_equals_the_signal_and_noise_has_the_declared_size() -> None:
    s = subject("ewalk", 5)
    quiet = simulate_trial(noise_free(s), np.random.default_rng(2))
    noisy = simulate_trial(s, np.random.default_rng(2))
    assert np.array_equal(
        quiet.trial.thigh_angle_deg, quiet.signal.thigh_angle_deg(quiet.trial.time_s)
    )
    assert np.array_equal(quiet.trial.grf, quiet.signal.grf_n(quiet.trial.time_s))
    residual = noisy.trial.thigh_angle_deg - quiet.trial.thigh_angle_deg
    assert np.std(residual) == pytest.approx(s.angle_noise_sd_deg, rel=0.1)


@pytest.mark.parametrize("kind", [None, "slow_sit"])
def test_angle_is_continuous_and_smooth(kind: str | None) -> None:
    sig = trial("autonomyo", 6, kind).signal
    t = np.arange(0.0, sig.duration_s, 1e-4)
    theta, vel = sig.true_angle(t)
    assert np.abs(np.diff(theta)).max() < 0.05  # no jumps (≤ 500 deg/s over 0.1 ms)
    assert np.abs(np.diff(vel)).max() < 2.0  # C1: θ̇ continuous (≤ 20 000 deg/s²)
    numeric = np.gradient(theta, t)
    assert np.abs(numeric - vel)[1:-1].max() < 0.2  # the analytic velocity is θ's derivative


# -- truth consistency -------------------------------------------------------------------------


def test_each_mhf_is_the_single_swing_maximum() -> None:
    for sim in (
        *typical_trials("ewalk")[:4],
        trial("ewalk", 7, "slow_sit"),
        trial("ewalk", 8, "misaligned"),
    ):
        sig, truth = sim.signal, sim.truth
        eps = np.array([-0.005, 0.0, 0.005])
        for t_mhf in truth.mhf_s:
            left, mid, right = sig.thigh_angle_deg(t_mhf + eps)
            assert mid > left
            assert mid > right
        assert np.abs(sig.thigh_velocity_deg_s(truth.mhf_s)).max() < 1e-3
        assert np.allclose(truth.mhf_angle_deg, sig.thigh_angle_deg(truth.mhf_s))
        # Exactly one + → − zero crossing of θ̇ in every swing, and a real swing speed.
        for start, end in zip(truth.toe_offs_s, truth.heel_strikes_s, strict=True):
            v = sig.thigh_velocity_deg_s(np.arange(start + 1e-4, end, 5e-4))
            assert np.sum((v[:-1] > 0) & (v[1:] <= 0)) == 1
            assert v.max() > 30.0
        assert len(truth.seated_peak_s) == 1
        assert not np.any(np.isin(truth.seated_peak_s, truth.mhf_s))


def test_grf_is_zero_in_swing_loaded_in_stance_with_a_crisp_onset() -> None:
    for sim in typical_trials("ewalk")[:4] + typical_trials("autonomyo")[:2]:
        sig, truth = sim.signal, sim.truth
        hs, to = truth.heel_strikes_s, truth.toe_offs_s
        assert np.all(to < hs)
        for start, end in zip(to, hs, strict=True):
            assert np.all(sig.grf_n(np.linspace(start + 1e-6, end - 1e-6, 50)) == 0.0)
        for land, lift in zip(hs[:-1], to[1:], strict=True):
            stance = sig.grf_n(np.linspace(land + 1e-3, lift - 1e-3, 200))
            assert stance.min() > 0.0
            # 20 % of this stance's peak within 15 ms of contact
            assert sig.grf_n(np.array([land + 0.015]))[0] >= 0.2 * stance.max()


@pytest.mark.parametrize("exo", EXOS)
def test_sitting_and_standing_load_the_foot_without_a_heel_strike(exo: str) -> None:
    for sim in typical_trials(exo)[:4]:
        sig, truth = sim.signal, sim.truth
        _, w_s = truth.real_transitions[0]
        _, s_w = truth.real_transitions[1]
        walk_peak = sig.grf_n(np.arange(0.0, w_s, 0.002)).max()
        first_step = truth.toe_offs_s[truth.toe_offs_s > s_w][0]
        sitting = sig.grf_n(np.arange(w_s - 0.3, first_step - 0.2, 0.002))
        assert sitting.min() >= 0.15 * walk_peak
        assert not np.any((truth.heel_strikes_s > w_s) & (truth.heel_strikes_s < first_step))


@pytest.mark.parametrize("exo", EXOS)
def test_typical_features_stay_inside_the_default_threshold_margins(exo: str) -> None:
    th = ThresholdSet.default(exo)
    band_lo, band_hi = THR_BAND_DEG[exo]
    ascent_window = {
        "ewalk": (th[Transition.SA_W] + 2.0, band_lo - 2.0),
        "autonomyo": (52.7, 54.3),
    }[exo]
    for sim in typical_trials(exo):
        truth = sim.truth
        modes = np.array([m.value for m in truth.mhf_modes])
        icf2, mhf = truth.icf2_deg(), truth.mhf_angle_deg
        walk, asc, desc = modes == "walk", modes == "stair_ascent", modes == "stair_descent"
        assert mhf[walk].max() < 40.0
        assert 0.3 <= icf2[walk].min()
        assert icf2[walk].max() <= th[Transition.SD_W] - 2.0
        assert ascent_window[0] <= mhf[asc].min()
        assert mhf[asc].max() <= ascent_window[1]
        assert 0.3 <= icf2[asc].min()
        assert icf2[asc].max() <= 4.5
        assert icf2[desc].min() >= th[Transition.W_SD] + 2.0
        assert icf2[desc].max() <= 21.0
        # One entry into the band (sitting down) at a typical speed, one exit (standing up).
        assert len(truth.thr_up_s) == 1
        assert len(truth.thr_down_s) == 1
        assert 35.0 <= truth.thr_up_velocity_deg_s[0] <= 80.0
        assert -80.0 <= truth.thr_down_velocity_deg_s[0] <= -35.0
        (_, w_s), (_, s_w) = truth.real_transitions[:2]
        assert w_s < truth.thr_up_s[0] < truth.seated_peak_s[0] < s_w < truth.thr_down_s[0]
        assert 85.0 - 4.0 <= truth.seated_peak_angle_deg[0] <= 95.0 + 4.0
        assert truth.thr_up_s[0] - w_s <= 0.95  # the band is entered soon after sitting starts


@pytest.mark.parametrize("exo", EXOS)
def test_outlier_kinds_produce_their_anomaly(exo: str) -> None:
    th = ThresholdSet.default(exo)
    slow = trial(exo, 21, "slow_sit").truth
    assert subject(exo, 21, "slow_sit").pre_sit_adjustment
    assert np.all(np.abs(slow.thr_up_velocity_deg_s) < 20.0)
    assert np.all(np.abs(slow.thr_down_velocity_deg_s) < 20.0)
    assert np.all(slow.thr_down_velocity_deg_s < th[Transition.S_W])

    low = trial(exo, 22, "low_stair_flexion").truth
    asc = np.array([m is Mode.STAIR_ASCENT for m in low.mhf_modes])
    assert low.mhf_angle_deg[asc].max() < th[Transition.W_SA] - 2.0

    small = trial(exo, 23, "small_step_descent").truth
    desc = np.array([m is Mode.STAIR_DESCENT for m in small.mhf_modes])
    assert small.icf2_deg()[desc].max() < th[Transition.SD_W]

    s = subject(exo, 24, "misaligned")
    assert 1.25 <= s.misalignment_gain <= 1.35
    assert 3.0 <= s.misalignment_offset_deg <= 6.0
    mis = trial(exo, 24, "misaligned")
    asc = np.array([m is Mode.STAIR_ASCENT for m in mis.truth.mhf_modes])
    true_mhf = mis.signal.true_thigh_angle_deg(mis.truth.mhf_s)
    assert np.allclose(
        mis.truth.mhf_angle_deg, s.misalignment_gain * true_mhf + s.misalignment_offset_deg
    )
    assert mis.truth.mhf_angle_deg[asc].min() > THR_BAND_DEG[exo][0]  # stair swings reach the band


def test_running_stairs_shortens_ascent_strides() -> None:
    s = subject("ewalk", 30)
    fast = replace(s, running_stairs=True, ascent_stride_time_s=0.9, ascent_stride_time_sd_s=0.02)
    truth = simulate_trial(fast, np.random.default_rng(1)).truth
    (_, up), (_, down) = truth.real_transitions[2:4]
    asc_hs = truth.heel_strikes_s[(truth.heel_strikes_s > up) & (truth.heel_strikes_s < down)]
    assert np.median(np.diff(asc_hs)) == pytest.approx(0.9, abs=0.06)


def test_pre_sit_shuffles_are_small_walking_steps() -> None:
    s = replace(subject("ewalk", 31), pre_sit_adjustment=True)
    truth = simulate_trial(s, np.random.default_rng(3)).truth
    _, w_s = truth.real_transitions[0]
    # The last swings before sitting are shuffles: low, small ICF-2, still in walk mode.
    shuffle = (truth.mhf_s < w_s) & (truth.mhf_angle_deg < 17.0)
    assert 2 <= np.sum(shuffle) <= 3
    assert np.all(truth.mhf_angle_deg[shuffle] >= 12.0)
    assert np.all(truth.icf2_deg()[shuffle] < 3.5)


@pytest.mark.parametrize("exo", EXOS)
def test_a_light_seat_is_the_same_subject_with_a_light_seated_foot(exo: str) -> None:
    for seed in (40, 41, 42):
        plain = subject(exo, seed)
        light = draw_subject(
            np.random.default_rng(seed), code=f"SIM-{seed:03d}", exo_model=exo, light_seat=True
        )
        assert light.light_seat
        assert not plain.light_seat
        assert LIGHT_SEAT_GRF_BW[0] <= light.seated_grf_bw <= LIGHT_SEAT_GRF_BW[1]
        assert replace(light, light_seat=False, seated_grf_bw=plain.seated_grf_bw) == plain
        sim = simulate_trial(light, np.random.default_rng(seed))
        assert sim.trial.metadata["habit"] == "light_seat"
        assert "habit" not in simulate_trial(plain, np.random.default_rng(seed)).trial.metadata
        truth, sig = sim.truth, sim.signal
        (_, w_s), (_, s_w) = truth.real_transitions[:2]
        # Seated, the foot is below the HS detector's release level (0.075 × the 95th
        # percentile of GRF, about the stance peak)...
        release = DetectorConfig().hs_release_fraction * np.percentile(sim.trial.grf, 95)
        seated = sig.grf_n(np.arange(truth.seated_peak_s[0], s_w, 0.002))
        assert seated.max() < 0.8 * release
        # ... and standing up loads it through the HS threshold after θ has left the band.
        on = DetectorConfig().hs_threshold_fraction * np.percentile(sim.trial.grf, 95)
        rising = np.arange(s_w, truth.toe_offs_s[truth.toe_offs_s > s_w][0], 0.002)
        loaded_at = rising[np.argmax(sig.grf_n(rising) >= on)]
        assert truth.thr_down_s[0] < loaded_at
        assert 30.0 <= sig.thigh_angle_deg(np.array([loaded_at]))[0] <= 65.0


def test_subject_durations_and_parameters_follow_the_documented_ranges() -> None:
    for i in range(20):
        s = subject("ewalk", 100 + i)
        assert 0.8 <= s.stride_time_s <= 1.25
        assert 45.0 <= s.body_mass_kg <= 110.0
        assert 1.2 <= s.sit_down_s <= 3.0
        assert 1.2 <= s.stand_up_s <= 3.5
        assert 0.0 <= s.standing_deg <= 8.0
        assert 85.0 <= s.seated_deg <= 95.0
        assert s.misalignment_gain == 1.0
        assert s.misalignment_offset_deg == 0.0
        assert 0.1 <= s.angle_noise_sd_deg <= 0.3
        assert 0.008 * s.body_weight_n <= s.grf_noise_sd_n <= 0.012 * s.body_weight_n
    assert subject("ewalk", 1).gait(Mode.WALK).stride_s == subject("ewalk", 1).stride_time_s
    with pytest.raises(ValueError, match="no strides"):
        subject("ewalk", 1).gait(Mode.SIT)


def test_templates_have_one_swing_maximum_and_a_provenance_line() -> None:
    from importlib.resources import files

    text = files("exotune.core.sim").joinpath("templates.csv").read_text(encoding="utf-8")
    assert text.startswith("# source:")
    for mode, tpl in stride_templates().items():
        tau = np.linspace(0.0, 1.0, 20001)
        theta, dtheta = tpl.angle(tau)
        swing = tau > STANCE_FRACTION[mode]
        d = dtheta[swing]
        assert np.sum((d[:-1] > 0) & (d[1:] <= 0)) == 1
        assert theta[0] == pytest.approx(theta[-1], abs=1e-9)  # periodic
        assert tpl.min_deg < tpl.hs_deg < tpl.mhf_deg
