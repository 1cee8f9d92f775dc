"""A mapping's channel transforms: each round-trips, through its inverse and through the reader.

The inverse of every transform (``angle_raw``, ``grf_raw``, ``time_raw``) writes a file's
columns from a trial; reading that file back with the mapping must give the trial again, for
any sign, scale, offset and unit (hypothesis draws them).
"""

from __future__ import annotations

from decimal import Decimal
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from exotune.core.recordings import (
    GRF_UNITS,
    TIME_UNITS,
    MappingError,
    angle_deg,
    angle_raw,
    grf_raw,
    grf_value,
    load_mapping,
    read_recording,
    time_raw,
    time_seconds,
)
from exotune.core.recordings.transforms import AngleColumn, LoadColumn
from recordings_synth import sim_trials

signs = st.sampled_from([1.0, -1.0])
scales = st.floats(1e-3, 1e3)
offsets = st.floats(-1e3, 1e3)
masses = st.floats(20.0, 200.0)
values = st.lists(st.floats(-1e4, 1e4), min_size=1, max_size=50).map(np.array)


@settings(max_examples=200, deadline=None)
@given(values, st.sampled_from(["deg", "rad"]), signs, st.floats(-90, 90))
def test_the_angle_transform_and_its_inverse(
    raw: np.ndarray, unit: str, sign: float, offset: float
) -> None:
    spec = AngleColumn("a", unit, sign, offset)
    assert np.allclose(angle_raw(angle_deg(raw, spec), spec), raw, rtol=1e-9, atol=1e-9)
    degrees = np.degrees(raw) if unit == "rad" else raw
    assert np.allclose(angle_deg(raw, spec), sign * degrees + offset)


@settings(max_examples=300, deadline=None)
@given(values, st.sampled_from(sorted(GRF_UNITS)), signs, scales, offsets, masses)
def test_the_grf_transform_and_its_inverse(
    raw: np.ndarray, unit: str, sign: float, scale: float, offset: float, mass: float
) -> None:
    spec = LoadColumn("g", None, sign, scale, offset, unit)
    grf = grf_value(raw, spec, mass)
    assert np.allclose(grf_raw(grf, spec, mass), raw, rtol=1e-9, atol=1e-6)
    # The documented formula: sign × scale × (value + offset), then newtons.
    to_newtons = {"N": 1.0, "kgf": 9.80665, "%BW": mass * 9.80665 / 100, "raw": 1.0}[unit]
    assert np.allclose(grf, sign * scale * (raw + offset) * to_newtons, rtol=1e-12)


def test_a_grf_in_percent_body_weight_needs_the_body_mass() -> None:
    spec = LoadColumn("g", None, 1.0, 1.0, 0.0, "%BW")
    assert grf_value(np.array([100.0]), spec, 70.0)[0] == pytest.approx(70 * 9.80665)
    with pytest.raises(ValueError, match="body mass"):
        grf_value(np.array([100.0]), spec)


@settings(max_examples=200, deadline=None)
@given(
    st.sampled_from(sorted(TIME_UNITS)),
    # The first stamp, in its unit: anything up to epoch seconds, and epoch seconds.
    st.integers(1, 2_000_000_000) | st.integers(1_600_000_000, 1_800_000_000),
    st.lists(st.integers(1, 10**6), min_size=1, max_size=40),  # intervals, in the last digit
    st.integers(0, 6),
)
def test_relative_times_are_exact_for_any_unit_and_epoch(
    unit: str, first: int, steps: list[int], decimals: int
) -> None:
    """Stamps written with ``decimals`` digits: each relative time is the exact decimal
    difference within 1 ns (float64 of an epoch in s is only good to 0.24 µs)."""
    scale = 10**decimals
    ticks = np.cumsum([first * scale, *steps])
    texts = [str(Decimal(int(t)) / scale) for t in ticks.tolist()]
    raw = np.array(texts, dtype=np.float64)
    relative = time_seconds(raw, texts, unit=unit, origin="first")
    exact = [
        float((Decimal(t) - Decimal(texts[0])) * Decimal(TIME_UNITS[unit]).normalize())
        for t in texts
    ]
    assert relative[0] == 0.0
    assert np.allclose(relative, exact, rtol=1e-12, atol=1e-9)
    as_written = time_seconds(raw, texts, unit=unit, origin="file")
    assert np.allclose(time_raw(as_written, unit=unit), raw, rtol=1e-12)
    assert np.allclose(
        time_raw(relative, unit=unit, first_stamp=float(raw[0])), raw, rtol=1e-12, atol=0
    )


def test_epoch_stamps_lose_nothing_where_float64_would() -> None:
    """250 Hz in epoch seconds with µs, and in epoch ns: float64 of the stamps rounds them
    (to 0.24 µs, to 256 ns); the times from the first stamp are exact."""
    expected = np.array([(4000 * k + (k % 3)) * 1e-6 for k in range(1000)])
    seconds = [f"{1_700_000_000 + 0.004 * k + (k % 3) * 1e-6:.6f}" for k in range(1000)]
    raw = np.array(seconds, dtype=np.float64)
    assert np.max(np.abs(time_seconds(raw, seconds, unit="s", origin="first") - expected)) < 1e-12
    assert np.max(np.abs((raw - raw[0]) - expected)) > 1e-8  # float64 first: lost
    nanoseconds = [str(1_700_000_000_000_000_000 + 4_000_000 * k + 1) for k in range(100)]
    ns = time_seconds(
        np.array(nanoseconds, dtype=np.float64), nanoseconds, unit="ns", origin="first"
    )
    assert np.allclose(ns, np.arange(100) * 0.004, rtol=0, atol=1e-15)


def _file(columns: dict[str, list[str]]) -> bytes:
    names = list(columns)
    rows = [",".join(names)]
    rows += [",".join(row) for row in zip(*columns.values(), strict=True)]
    return ("\n".join(rows) + "\n").encode()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from(["deg", "rad"]),
    signs,
    st.floats(-20, 20),
    st.sampled_from(sorted(GRF_UNITS)),
    signs,
    scales,
    st.floats(-50, 50),
    masses,
    st.sampled_from(sorted(TIME_UNITS)),
    st.sampled_from(["first", "file"]),
    st.floats(0, 1.8e9),
)
def test_a_file_written_with_the_inverse_transforms_reads_back_as_the_trial(
    angle_unit: str,
    angle_sign: float,
    angle_offset: float,
    grf_unit: str,
    grf_sign: float,
    grf_scale: float,
    grf_offset: float,
    mass: float,
    time_unit: str,
    origin: str,
    start_s: float,
) -> None:
    trial = sim_trials(1)[0]
    n = 600
    spec_a = AngleColumn("theta", angle_unit, angle_sign, angle_offset)
    spec_g = LoadColumn("force", None, grf_sign, grf_scale, grf_offset, grf_unit)
    stamps = time_raw(trial.time_s[:n], unit=time_unit, first_stamp=start_s / TIME_UNITS[time_unit])
    data = _file(
        {
            "stamp": [repr(float(t)) for t in stamps],
            "theta": [repr(float(v)) for v in angle_raw(trial.thigh_angle_deg[:n], spec_a)],
            "force": [repr(float(v)) for v in grf_raw(trial.grf[:n], spec_g, mass)],
        }
    )
    mapping: dict[str, Any] = {
        "time": {"column": "stamp", "unit": time_unit, "origin": origin, "tolerance": 0.2},
        "angle": {"right": {"column": "theta", "unit": angle_unit, "sign": int(angle_sign),
                            "offset_deg": angle_offset}},
        "grf": {"right": {"column": "force", "unit": grf_unit, "sign": int(grf_sign),
                          "scale": grf_scale, "offset": grf_offset}},
    }  # fmt: skip
    result = read_recording(data, name="t.csv", mapping=load_mapping(mapping), body_mass_kg=mass)
    assert result.ok, result.problems
    got = result.trial
    assert got is not None
    assert np.allclose(got.thigh_angle_deg, trial.thigh_angle_deg[:n], atol=1e-6)
    assert np.allclose(got.grf, trial.grf[:n], rtol=1e-9, atol=1e-6)
    shift = 0.0 if origin == "first" else float(stamps[0]) * TIME_UNITS[time_unit]
    assert np.allclose(got.time_s - shift, trial.time_s[:n] - trial.time_s[0], atol=2e-6)
    assert got.metadata["grf_unit"] == ("raw" if grf_unit == "raw" else "N")


def test_a_side_not_known_is_imported_as_the_right_leg_and_said_so() -> None:
    text = "t,a,g\n" + "".join(
        f"{k / 100},{20 + 15 * np.sin(k / 10):.3f},{max(0.0, 600 * np.sin(k / 16)):.1f}\n"
        for k in range(400)
    )
    mapping = load_mapping(
        {
            "leg": "unknown",
            "time": {"column": "t"},
            "angle": {"unknown": {"column": "a"}},
            "grf": {"unknown": {"column": "g"}},
        }
    )
    result = read_recording(text.encode(), name="u.csv", mapping=mapping)
    assert result.trial is not None, result.problems
    assert result.trial.metadata["leg"] == "right"  # the method's leg (paper V-D)
    assert result.trial.metadata["leg_as_recorded"] == "unknown"
    assert mapping.pick_leg("unknown") == "unknown"
    with pytest.raises(MappingError) as caught:
        mapping.pick_leg("left")
    assert str(caught.value) == "mapping key 'angle.left': the mapping has no angle of the left leg"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            {"grf": {"right": {"column": "g", "sign": 0}}},
            "mapping key 'grf.right.sign': must be 1 or -1 (-1: the force is negative when "
            "loaded), got 0",
        ),
        (
            {"grf": {"right": {"column": "g", "scale": -2}}},
            "mapping key 'grf.right.scale': must be a positive number (flip with "
            "grf.right.sign = -1), got -2.0",
        ),
        (
            {"grf": {"right": {"column": "g", "unit": "lbf"}}},
            "mapping key 'grf.right.unit': must be one of N, kgf, %BW, raw, got 'lbf'",
        ),
        (
            {"grf": {"right": {"column": "g", "offset": "3"}}},
            "mapping key 'grf.right.offset': must be an integer or a number, got '3'",
        ),
        (
            {"grf": {"right": {"column": "g", "loaded_values": ["1"], "sign": -1}}},
            "mapping key 'grf.right': a loaded flag (loaded_values) is 0 or 1: it takes no "
            "sign, scale, offset or unit",
        ),
        (
            {"time": {"column": "t", "origin": "epoch"}},
            "mapping key 'time.origin': must be 'first' (times from the first stamp) or 'file' "
            "(as written), got 'epoch'",
        ),
        (
            {"leg": "unknown"},
            "mapping key 'leg': must be a leg the mapping has (right), got 'unknown'; a "
            "recording whose side is not known names its tables angle.unknown and grf.unknown",
        ),
        (
            {
                "angle": {"right": {"column": "a"}, "unknown": {"column": "b"}},
                "grf": {"right": {"column": "g"}, "unknown": {"column": "h"}},
            },
            "mapping key 'angle.unknown': a recording of unknown side has one leg only; drop "
            "angle.left/angle.right (or, if the sides are known, name them and drop "
            "angle.unknown)",
        ),
        (
            {"checks": {"ignore": ["stuck", "radians"]}},
            "mapping key 'checks.ignore': no check 'radians'; checks: grf_negative, grf_noise, "
            "grf_unloaded, angle_radians, flat, stuck, rate_drift",
        ),
        (
            {"grf": {"right": {"column": "g", "sgn": -1}}},
            "mapping key 'grf.right.sgn': unknown key; did you mean 'grf.right.sign'? (allowed "
            "here: column, loaded_values, offset, scale, sign, unit)",
        ),
    ],
)
def test_every_transform_mistake_names_its_key(change: dict[str, Any], message: str) -> None:
    base: dict[str, Any] = {
        "time": {"column": "t"},
        "angle": {"right": {"column": "a"}},
        "grf": {"right": {"column": "g"}},
    }
    with pytest.raises(MappingError) as caught:
        load_mapping(base | change)
    assert str(caught.value) == message


def test_a_loaded_flag_extending_a_preset_with_identity_transforms_is_fine() -> None:
    mapping = load_mapping('extends = "exomove"\n[grf.right]\nloaded_values = ["1"]\n')
    assert mapping.grf["right"].loaded_values == ("1",)
    preset = load_mapping('extends = "exomove"\n')
    assert preset.grf["right"].unit == "raw"
    assert preset.time_origin == "first"
