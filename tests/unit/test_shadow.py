"""Shadow replay (core/shadow.py): chunk by chunk, the modes of the offline replay.

The slow reference is the offline pipeline over the whole trial — ``process_trial`` and
``replay`` — with the GRF reference the replay froze (``calibrated_reference``).
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exotune.core.fsm import replay
from exotune.core.pipeline import process_trial
from exotune.core.recordings import load_mapping, read_recording
from exotune.core.shadow import ShadowConfig, ShadowReplay, calibrated_reference, with_reference
from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import read_trial
from exotune.core.types import MODE_CODES, Mode, ThresholdSet, Transition
from prosthesis_logs import MAPPING_TOML, opensim_walk, prosthesis_log, simulated_outlier

#: A candidate unlike Table I (so its switches are its own): lower W-SA, higher W-SD.
CANDIDATE = ThresholdSet.default("ewalk").with_values(
    {Transition.W_SA: 38.0, Transition.SA_W: 36.0, Transition.W_SD: 9.0, Transition.SD_W: 6.0}
)


@cache
def simulated(profile: str, seed: int) -> tuple[Trial, ...]:
    cohort = simulate_cohort(1, seed=seed, exo_model="ewalk", profile=profile, n_trials=2)
    return tuple(s.trial for s in cohort[0][1])


def offline_modes(trial: Trial, thresholds: ThresholdSet) -> np.ndarray:
    """The slow reference: the whole trial, offline, with the replay's frozen reference."""
    config = ShadowConfig()
    reference = calibrated_reference(
        trial.time_s, trial.grf, thresholds.detector, config.calibration_s
    )
    if reference is None:  # shorter than the calibration: the replay's flush
        reference = float(np.percentile(trial.grf, thresholds.detector.hs_reference_percentile))
    effective = with_reference(thresholds, reference)
    processed = process_trial(trial, effective)
    return replay(processed.events, effective).mode_per_sample()


def chunked_modes(
    trial: Trial, thresholds: ThresholdSet, sizes: list[int]
) -> tuple[np.ndarray, ShadowReplay]:
    """Feed the trial in chunks of ``sizes`` (cycled), then flush; all modes in order."""
    shadow = ShadowReplay(thresholds, trial.sample_rate_hz)
    out, k, i = [], 0, 0
    velocity = trial.thigh_velocity_deg_s
    while i < len(trial):
        part = slice(i, i + sizes[k % len(sizes)])
        out.append(
            shadow.feed(
                trial.time_s[part],
                trial.thigh_angle_deg[part],
                trial.grf[part],
                None if velocity is None else velocity[part],
            )
        )
        i, k = part.stop, k + 1
    out.append(shadow.flush())
    return np.concatenate(out), shadow


def prosthesis_trial() -> Trial:
    result = read_recording(
        prosthesis_log(simulated_outlier()).text.encode(),
        name="log.csv",
        mapping=load_mapping(MAPPING_TOML),
    )
    assert result.ok, result.problems
    assert result.trial is not None
    return result.trial


@pytest.mark.parametrize("profile", ["typical", "outlier"])
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("size", [1, 10, 50, 333])
def test_simulated_trials_of_both_profiles_give_the_offline_modes(
    profile: str, seed: int, size: int
) -> None:
    for trial in simulated(profile, seed):
        for thresholds in (ThresholdSet.default("ewalk"), CANDIDATE):
            expected = offline_modes(trial, thresholds)
            modes, shadow = chunked_modes(trial, thresholds, [size])
            assert len(modes) == len(trial)
            assert np.array_equal(modes, expected)
            assert shadow.fallback_windows == 0
            assert shadow.n_decided == len(trial)


def test_the_candidate_switches_differently_from_table_i_on_the_test_trials() -> None:
    """So that the tests above can tell the two sets apart."""
    trial = simulated("outlier", 0)[0]
    assert not np.array_equal(
        offline_modes(trial, ThresholdSet.default("ewalk")), offline_modes(trial, CANDIDATE)
    )


def test_the_real_recording_tiled_gives_the_offline_modes() -> None:
    trial = opensim_walk(strides=12)
    for size in (1, 13, 60):
        modes, shadow = chunked_modes(trial, CANDIDATE, [size])
        assert np.array_equal(modes, offline_modes(trial, CANDIDATE))
        assert shadow.fallback_windows == 0


def test_the_real_recording_shorter_than_the_calibration_is_decided_at_flush(
    data_dir: Path,
) -> None:
    trial = read_trial(data_dir / "opensim_subject01_walk1.csv")
    assert trial.duration_s < ShadowConfig().calibration_s
    shadow = ShadowReplay(CANDIDATE, trial.sample_rate_hz)
    assert len(shadow.feed(trial.time_s, trial.thigh_angle_deg, trial.grf)) == 0
    assert shadow.n_decided == 0
    assert shadow.grf_reference is None
    modes = shadow.flush()
    assert np.array_equal(modes, offline_modes(trial, CANDIDATE))


def test_a_prosthesis_log_gives_the_offline_modes() -> None:
    trial = prosthesis_trial()
    for size in (1, 25, 250):
        modes, shadow = chunked_modes(trial, CANDIDATE, [size])
        assert np.array_equal(modes, offline_modes(trial, CANDIDATE))
        assert shadow.fallback_windows == 0


def test_device_velocity_is_used_when_every_sample_has_it() -> None:
    base = simulated("typical", 1)[0]
    rng = np.random.default_rng(3)
    velocity = np.gradient(base.thigh_angle_deg, base.time_s) + rng.normal(0, 2.0, len(base))
    trial = Trial(
        time_s=base.time_s,
        thigh_angle_deg=base.thigh_angle_deg,
        grf=base.grf,
        thigh_velocity_deg_s=velocity,
        metadata=base.metadata,
    )
    modes, _ = chunked_modes(trial, CANDIDATE, [37])
    assert np.array_equal(modes, offline_modes(trial, CANDIDATE))


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    sizes=st.lists(st.integers(min_value=1, max_value=700), min_size=1, max_size=8),
    which=st.sampled_from([("typical", 0), ("outlier", 1), ("outlier", 2)]),
)
def test_any_chunking_from_one_sample_to_seven_seconds_gives_the_offline_modes(
    sizes: list[int], which: tuple[str, int]
) -> None:
    trial = simulated(*which)[1]
    modes, _ = chunked_modes(trial, CANDIDATE, sizes)
    assert np.array_equal(modes, offline_modes(trial, CANDIDATE))


def test_nothing_is_decided_before_the_calibration_then_every_sample_so_far() -> None:
    trial = simulated("typical", 0)[0]
    fs = trial.sample_rate_hz
    shadow = ShadowReplay(CANDIDATE, fs)
    first = int(4 * fs)
    assert (
        len(shadow.feed(trial.time_s[:first], trial.thigh_angle_deg[:first], trial.grf[:first]))
        == 0
    )
    second = slice(first, int(6 * fs))
    decided = shadow.feed(trial.time_s[second], trial.thigh_angle_deg[second], trial.grf[second])
    assert len(decided) == int(6 * fs)
    expected = float(np.percentile(trial.grf[trial.time_s - trial.time_s[0] < 5.0], 95.0))
    assert shadow.grf_reference == expected


def test_a_fixed_reference_of_the_set_is_used_from_the_first_sample() -> None:
    trial = simulated("typical", 0)[0]
    fixed = with_reference(CANDIDATE, 700.0)
    shadow = ShadowReplay(fixed, trial.sample_rate_hz)
    assert len(shadow.feed(trial.time_s[:10], trial.thigh_angle_deg[:10], trial.grf[:10])) == 10
    assert shadow.grf_reference == 700.0
    modes, _ = chunked_modes(trial, fixed, [50])
    expected = replay(process_trial(trial, fixed).events, fixed).mode_per_sample()
    assert np.array_equal(modes, expected)


def test_rebuilt_from_a_stored_prefix_it_continues_as_if_never_stopped() -> None:
    trial = simulated("outlier", 0)[0]
    cut = 2345
    prefix = {
        "time_s": trial.time_s[:cut],
        "thigh_angle_deg": trial.thigh_angle_deg[:cut],
        "grf": trial.grf[:cut],
    }
    shadow = ShadowReplay.rebuild(CANDIDATE, trial.sample_rate_hz, prefix)
    assert shadow.n_samples == shadow.n_decided == cut
    rest = []
    for i in range(cut, len(trial), 50):
        part = slice(i, i + 50)
        rest.append(shadow.feed(trial.time_s[part], trial.thigh_angle_deg[part], trial.grf[part]))
    expected = offline_modes(trial, CANDIDATE)
    assert np.array_equal(np.concatenate(rest), expected[cut:])
    assert shadow.mode is Mode.from_code(int(expected[-1]))


def test_standing_still_longer_than_the_buffer_falls_back_and_still_decides_every_sample() -> None:
    fs = 100.0
    n = int(45 * fs)
    time_s = np.arange(n) / fs
    standing = Trial(
        time_s=time_s,
        thigh_angle_deg=np.full(n, 5.0),
        grf=np.full(n, 600.0),
        metadata={"sample_rate_hz": "100"},
    )
    modes, shadow = chunked_modes(standing, CANDIDATE, [50])
    assert len(modes) == n
    assert set(modes.tolist()) == {MODE_CODES[Mode.WALK]}
    assert shadow.fallback_windows >= 1
    assert shadow.n_samples - shadow._start <= int(31 * fs)  # the buffer stays bounded
