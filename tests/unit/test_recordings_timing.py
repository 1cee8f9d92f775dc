"""Rate detection and resampling of recorded files, against a slow per-sample reference."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exotune.core.recordings import (
    load_mapping,
    read_recording,
    resample_hold,
    resample_linear,
    uniform_grid,
)
from exotune.core.trialio import THIGH_ANGLE_RANGE_DEG, format_trial, parse_trial

MAPPING: dict[str, Any] = {
    "name": "timing",
    "time": {"column": "t"},
    "angle": {"right": {"column": "a"}},
    "grf": {"right": {"column": "g"}},
    "labels": {"column": "m"},
}
MODES = ("walk", "sit", "stair_ascent", "stair_descent")


def reference_linear(time_s: list[float], values: list[float], t: float) -> float:
    """Linear interpolation at ``t`` by walking the samples (slow, obviously right)."""
    for k in range(len(time_s) - 1):
        if time_s[k] <= t <= time_s[k + 1]:
            w = (t - time_s[k]) / (time_s[k + 1] - time_s[k])
            return values[k] + w * (values[k + 1] - values[k])
    return values[-1] if t > time_s[-1] else values[0]


def reference_hold(time_s: list[float], values: list[int], t: float) -> int:
    """The last sample at or before ``t``."""
    held = values[0]
    for k, at in enumerate(time_s):
        if at <= t:
            held = values[k]
    return held


def recording(time_s: np.ndarray, angle: np.ndarray, grf: np.ndarray, modes: list[str]) -> bytes:
    rows = ["t,a,g,m"]
    columns = zip(time_s.tolist(), angle.tolist(), grf.tolist(), modes, strict=True)
    rows += [f"{t!r},{a!r},{g!r},{m}" for t, a, g, m in columns]
    return ("\n".join(rows) + "\n").encode()


def gait_grf(time_s: np.ndarray, seed: int = 0) -> np.ndarray:
    """A GRF shaped like strides (1.1 s, loaded half of each) with sensor noise."""
    noise = np.random.default_rng(seed).uniform(0, 10, len(time_s))
    return np.clip(800 * np.sin(2 * np.pi * time_s / 1.1), 0, None) + noise


def jittered(rate_hz: float, n: int, jitter: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.arange(n) / rate_hz + rng.uniform(-jitter, jitter, n) / rate_hz


def test_irregular_timing_is_resampled_like_the_per_sample_reference() -> None:
    time_s = jittered(100.0, 300, 0.3, seed=1)
    angle = 30 + 20 * np.sin(time_s * 5)
    grf = gait_grf(time_s, seed=7)
    modes = [MODES[(k // 70) % 4] for k in range(len(time_s))]
    as_written = MAPPING | {"time": {"column": "t", "origin": "file"}}
    result = read_recording(
        recording(time_s, angle, grf, modes), name="j.csv", mapping=load_mapping(as_written)
    )
    assert result.ok
    assert result.resampled
    assert result.sample_rate_hz == pytest.approx(100.0, rel=0.05)
    assert result.jitter is not None
    assert result.jitter > 0.05
    trial = result.trial
    assert trial is not None
    assert trial.mode is not None
    rate = float(trial.metadata["sample_rate_hz"])
    assert rate == pytest.approx(result.sample_rate_hz)
    assert np.allclose(np.diff(trial.time_s), 1 / rate)
    assert trial.time_s[0] == time_s[0]
    assert trial.time_s[-1] <= time_s[-1]
    t_list, a_list, g_list = time_s.tolist(), angle.tolist(), grf.tolist()
    codes = [MODES.index(m) for m in modes]
    for k, t in enumerate(trial.time_s.tolist()):
        assert trial.thigh_angle_deg[k] == pytest.approx(reference_linear(t_list, a_list, t))
        assert trial.grf[k] == pytest.approx(reference_linear(t_list, g_list, t))
        assert trial.mode[k] == reference_hold(t_list, codes, t)
    # The resampled trial is a valid exotune trial file.
    again = parse_trial(format_trial(trial), name="again.csv")
    assert len(again) == len(trial)


def test_regular_timing_is_kept_and_a_requested_rate_resamples() -> None:
    time_s = np.arange(200) / 100.0
    angle, grf = np.linspace(0, 50, 200), np.linspace(0, 1, 200)
    data = recording(time_s, angle, grf, ["walk"] * 200)
    kept = read_recording(data, name="r.csv", mapping=load_mapping(MAPPING))
    assert kept.ok
    assert not kept.resampled
    assert kept.trial is not None
    assert np.array_equal(kept.trial.time_s, time_s)
    halved = read_recording(
        data,
        name="r.csv",
        mapping=load_mapping(MAPPING | {"time": {"column": "t", "resample_hz": 50}}),
    )
    assert halved.ok
    assert halved.resampled
    assert halved.trial is not None
    assert len(halved.trial) == 100
    assert np.allclose(halved.trial.thigh_angle_deg, angle[::2])


def test_grid_and_hold_helpers() -> None:
    grid = uniform_grid(1.0, 1.05, 100.0)
    assert np.allclose(grid, [1.0, 1.01, 1.02, 1.03, 1.04, 1.05])
    time_s = np.array([0.0, 0.1, 0.3])
    assert list(resample_hold(time_s, np.array([1, 2, 3], dtype=np.int8), grid - 1)) == [1] * 6
    assert resample_linear(time_s, np.array([0.0, 1.0, 3.0]), np.array([0.2]))[0] == 2.0


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    rate_hz=st.floats(5, 2000),
    n=st.integers(0, 120),
    jitter=st.floats(0, 0.9),
    drop=st.lists(st.integers(0, 119), max_size=10),
    swap=st.booleans(),
    angle_scale=st.floats(0.1, 300),
    seed=st.integers(0, 2**16),
    decimals=st.sampled_from([None, 2, 3]),
    odd_label=st.sampled_from(["", '"', '"walk"', 'wa"lk', '"x', "x"]),
    long_field=st.booleans(),
    odd_row=st.integers(0, 119),
)
def test_import_never_crashes_problems_or_a_trial(
    rate_hz: float,
    n: int,
    jitter: float,
    drop: list[int],
    swap: bool,
    angle_scale: float,
    seed: int,
    decimals: int | None,
    odd_label: str,
    long_field: bool,
    odd_row: int,
) -> None:
    rng = np.random.default_rng(seed)
    time_s = jittered(rate_hz, n, jitter, seed)
    if decimals is not None:  # coarse time stamps (a logger writing ms or cs)
        time_s = np.round(time_s, decimals)
    keep = np.ones(n, dtype=bool)
    keep[[d for d in drop if d < n]] = False
    time_s = time_s[keep]
    if swap and len(time_s) > 3:
        time_s[[1, 2]] = time_s[[2, 1]]
    angle = rng.uniform(-1, 1, len(time_s)) * angle_scale
    grf = gait_grf(time_s, seed)
    modes = [MODES[int(i)] for i in rng.integers(0, 4, len(time_s))]
    if odd_label and odd_row < len(modes):  # quotes, and fields beyond csv's field limit
        modes[odd_row] = odd_label + "x" * (140_000 if long_field else 0)
    result = read_recording(
        recording(time_s, angle, grf, modes), name="h.csv", mapping=load_mapping(MAPPING)
    )
    if result.trial is None:
        assert result.problems
        return
    assert not result.problems
    trial = result.trial
    low, high = THIGH_ANGLE_RANGE_DEG
    assert np.all((trial.thigh_angle_deg >= low) & (trial.thigh_angle_deg <= high))
    assert np.all(np.diff(trial.time_s) > 0)
    assert math.isfinite(float(trial.metadata["sample_rate_hz"]))
    parse_trial(format_trial(trial), name="h.csv")  # a valid exotune trial


@pytest.mark.parametrize("rate_hz", [300.0, 256.0, 150.0, 120.0])
def test_the_rate_of_ms_rounded_time_stamps_is_detected_within_half_a_percent(
    rate_hz: float,
) -> None:
    n = 3000
    time_s = np.round(np.arange(n) / rate_hz, 3)  # a logger writing milliseconds
    angle = 20 + 10 * np.sin(np.arange(n) / 20)
    data = recording(time_s, angle, gait_grf(time_s), ["walk"] * n)
    result = read_recording(data, name="ms.csv", mapping=load_mapping(MAPPING))
    assert result.trial is not None, result.problems
    assert result.sample_rate_hz is not None
    assert result.sample_rate_hz == pytest.approx(rate_hz, rel=0.005)
    stored = float(result.trial.metadata["sample_rate_hz"])
    assert stored == pytest.approx(rate_hz, rel=0.005)
    assert result.trial.sample_rate_hz == pytest.approx(rate_hz, rel=0.005)
