"""Plausibility checks on recordings shaped like a powered knee-ankle prosthesis's logs.

The logs (tests/prosthesis_logs.py) re-shape the REAL OpenSim walking recording and a trial
of the simulator's second profile: 250 Hz, epoch time stamps, a thigh angle in degrees, a
load cell negative in compression, no side. Each problem a real log has is found with a
message naming the file, the column and what to change; with the right mapping the import
evaluates with the source's heel strikes.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from exotune.core.pipeline import evaluate
from exotune.core.recordings import FileResult, load_mapping, read_recording
from exotune.core.trial import Trial
from exotune.core.types import ThresholdSet
from prosthesis_logs import (
    LOG_RATE_HZ,
    MAPPING_TOML,
    heel_strikes_s,
    opensim_walk,
    prosthesis_log,
    simulated_outlier,
)

SOURCES = {"opensim": opensim_walk, "simulated": simulated_outlier}


def read(text: str, toml: str = MAPPING_TOML, **kwargs: Any) -> FileResult:
    return read_recording(text.encode(), name="log.csv", mapping=load_mapping(toml), **kwargs)


def messages(found: tuple[Any, ...]) -> list[str]:
    return [str(p) for p in found]


def with_mapping(*changes: tuple[str, str], ignore: str = "") -> str:
    """The worked example's mapping with each ``(old, new)`` text replaced once, and the
    check ``ignore`` switched off."""
    toml = MAPPING_TOML
    for old, new in changes:
        assert old in toml
        toml = toml.replace(old, new, 1)
    return toml + (f'\n[checks]\nignore = ["{ignore}"]\n' if ignore else "")


def column(text: str, name: str, values: list[str]) -> str:
    """The log with one column's values replaced."""
    lines = text.rstrip("\n").split("\n")
    index = lines[0].split(",").index(name)
    out = [lines[0]]
    for line, value in zip(lines[1:], values, strict=True):
        fields = line.split(",")
        fields[index] = value
        out.append(",".join(fields))
    return "\n".join(out) + "\n"


# --- the right mapping: the source's heel strikes and accuracy --------------------------------


@pytest.mark.parametrize("source", sorted(SOURCES))
def test_a_prosthesis_log_imported_with_sign_minus_1_has_the_sources_heel_strikes(
    source: str,
) -> None:
    trial = SOURCES[source]()
    result = read(prosthesis_log(trial).text)
    assert result.ok, result.problems
    assert result.warnings == ()
    imported = result.trial
    assert imported is not None
    assert (imported.metadata["leg"], imported.metadata["leg_as_recorded"]) == ("right", "unknown")
    assert imported.time_s[0] == 0.0  # epoch stamps, from the first
    assert imported.sample_rate_hz == pytest.approx(LOG_RATE_HZ, rel=1e-3)
    expected, got = heel_strikes_s(trial), heel_strikes_s(imported)
    assert len(expected) >= 8
    assert len(got) == len(expected)
    # Within one sample of the source plus one of the log (linear resampling moves a crossing
    # by at most a source interval).
    tolerance = 1 / trial.sample_rate_hz + 1 / LOG_RATE_HZ
    assert np.max(np.abs(got - expected)) <= tolerance


def test_the_imported_simulated_log_evaluates_as_its_source() -> None:
    source = simulated_outlier()
    imported = read(prosthesis_log(source).text).trial
    assert imported is not None
    thresholds = ThresholdSet.default("ewalk")
    (want,) = evaluate([source], thresholds).trials
    (got,) = evaluate([imported], thresholds).trials
    assert [(d.transition, d.detected) for d in got.detections] == [
        (d.transition, d.detected) for d in want.detections
    ]
    assert len(got.detections) == 6
    for a, b in zip(got.detections, want.detections, strict=True):
        if a.detected_time_s is not None and b.detected_time_s is not None:
            assert abs(a.detected_time_s - b.detected_time_s) <= 1 / 100 + 1 / LOG_RATE_HZ
    assert got.false_switches == want.false_switches == ()


@pytest.mark.parametrize("source", sorted(SOURCES))
def test_the_compression_negative_load_cell_read_as_it_is_is_refused(source: str) -> None:
    """Issue 18: without sign = -1 the import said 0 problems, then evaluate went wrong."""
    trial = SOURCES[source]()
    text = prosthesis_log(trial).text
    result = read(text, with_mapping(("sign = -1", "sign = 1")))
    (problem,) = messages(result.problems)
    assert problem.startswith("log.csv, column loadcell_fz: the GRF is mostly negative (1st ")
    assert problem.endswith(
        ": it looks compression-negative; set grf.unknown.sign = -1 (or, if it does rise "
        "when loaded, correct its zero with grf.unknown.offset)"
    )
    # What it would have stored: heel strikes in the load cell's noise, not the source's.
    ignored = read(text, with_mapping(("sign = -1", "sign = 1"), ignore="grf_negative"))
    assert ignored.trial is not None
    assert len(heel_strikes_s(ignored.trial)) != len(heel_strikes_s(trial))


# --- every problem a real log has ----------------------------------------------------------


@pytest.mark.parametrize("source", sorted(SOURCES))
def test_an_angle_in_radians_read_as_degrees_is_refused(source: str) -> None:
    result = read(prosthesis_log(SOURCES[source](), variant="radians").text)
    (problem,) = messages(result.problems)
    assert problem.startswith(
        "log.csv, column thigh_angle: the thigh angle read in degrees never goes beyond ±3.2 "
        "(largest |value| "
    )
    assert problem.endswith(': it looks like radians; set angle.unknown.unit = "rad"')
    fixed = read(
        prosthesis_log(SOURCES[source](), variant="radians").text,
        with_mapping(('unit = "deg"', 'unit = "rad"')),
    )
    assert fixed.ok, fixed.problems


def test_a_stuck_imu_is_a_warning_with_its_lines() -> None:
    log = prosthesis_log(opensim_walk(), variant="stuck")
    result = read(log.text)
    assert result.ok  # a warning stores the file, and says so
    (warning,) = messages(result.warnings)
    start = len(log.time_s) // 2 + 2  # the header is line 1
    assert warning.startswith(f"log.csv, line {start}, column thigh_angle: the value ")
    assert warning.endswith(
        f" repeats on 750 samples (3 s, lines {start}-{start + 749}): is the sensor stuck "
        "there? (the samples are imported as they are)"
    )


def test_short_nan_dropouts_are_bridged_with_a_warning_and_a_long_run_refused() -> None:
    short = read(prosthesis_log(opensim_walk(), variant="nan_short").text)
    assert short.ok, short.problems
    (warning,) = messages(short.warnings)
    assert warning.startswith(
        "log.csv, line 202, column loadcell_fz: no value (NaN) on 13 sample(s) in 6 run(s), "
        "bridged by linear interpolation (the longest "
    )
    assert short.trial is not None
    assert np.all(np.isfinite(short.trial.grf))
    long = read(prosthesis_log(opensim_walk(), variant="nan_long").text)
    (problem,) = messages(long.problems)
    assert problem.endswith(
        "no value (NaN) on 125 samples, lines 835-959 (0.504 s), longer than time.max_gap_s = "
        "0.1 s: interpolating would invent gait; cut the file there, or raise time.max_gap_s"
    )
    assert problem.startswith("log.csv, line 835, column loadcell_fz: ")
    relaxed = read(
        prosthesis_log(opensim_walk(), variant="nan_long").text,
        with_mapping(('origin = "first"', 'origin = "first"\nmax_gap_s = 0.6')),
    )
    assert relaxed.ok, relaxed.problems
    assert len(relaxed.warnings) == 1


def test_a_drifting_rate_is_a_warning() -> None:
    result = read(prosthesis_log(simulated_outlier(), variant="drift").text)
    assert result.ok, result.problems
    (warning,) = messages(result.warnings)
    assert warning.startswith("log.csv, column timestamp: the sample rate drifts by ")
    assert "Hz in the 2 s from line 2, " in warning
    assert warning.endswith(
        "the time stamps are taken as the true sampling times (if the logger wrote nominal "
        "times instead, they are wrong)"
    )
    assert read(prosthesis_log(simulated_outlier()).text).warnings == ()  # jitter is no drift


def test_a_force_column_of_noise_or_of_one_value_is_refused() -> None:
    log = prosthesis_log(opensim_walk())
    noise = np.random.default_rng(5).normal(0.0, 2.0, len(log.time_s))
    text = column(log.text, "loadcell_fz", [f"{v:.2f}" for v in noise])
    (problem,) = messages(read(text).problems)
    assert problem.startswith(
        "log.csv, column loadcell_fz: the GRF never rises above its noise (1st to 99th percentile "
    )
    assert problem.endswith("is grf.unknown.column the force under the foot?")
    battery = read(log.text, with_mapping(('column = "loadcell_fz"', 'column = "battery_v"')))
    assert messages(battery.problems) == [
        "log.csv, column battery_v: the column holds one value (36.0) on every sample: is it "
        "the right column, and was the sensor connected?"
    ]


def test_a_grf_that_never_unloads_is_a_warning_naming_the_offset() -> None:
    result = read(
        prosthesis_log(opensim_walk()).text, with_mapping(("sign = -1", "sign = -1\noffset = -500"))
    )
    assert result.ok, result.problems
    (warning,) = messages(result.warnings)
    assert warning.startswith("log.csv, column loadcell_fz: the GRF has no loaded phase: ")
    assert warning.endswith(
        "so no heel strike is found in this file (none in a trial of sitting only; otherwise "
        "correct its zero with grf.unknown.offset, or check grf.unknown.column)"
    )


def test_a_check_the_mapping_ignores_is_not_run() -> None:
    text = prosthesis_log(opensim_walk(), variant="stuck").text
    quiet = read(text, with_mapping(ignore="stuck"))
    assert quiet.ok
    assert quiet.warnings == ()


# --- GRF units --------------------------------------------------------------------------------


def _percent_body_weight(trial: Trial, mass_kg: float) -> str:
    """The plain log with its force in % body weight, positive (a force plate's export)."""
    log = prosthesis_log(trial)
    force = np.interp(log.time_s, trial.time_s - trial.time_s[0], trial.grf)
    return column(log.text, "loadcell_fz", [f"{v:.4f}" for v in 100 * force / (mass_kg * 9.80665)])


def test_percent_body_weight_uses_the_subjects_body_mass() -> None:
    trial = opensim_walk()
    text = _percent_body_weight(trial, 72.6)
    toml = with_mapping(("sign = -1", "sign = 1"), ('unit = "N"', 'unit = "%BW"'))
    result = read(text, toml, body_mass_kg=72.6, subject="P01")
    assert result.ok, result.problems
    assert result.trial is not None
    assert result.trial.metadata["grf_unit"] == "N"
    assert float(np.max(result.trial.grf)) == pytest.approx(float(np.max(trial.grf)), rel=0.01)
    missing = read(text, toml, subject="P01")
    assert messages(missing.problems) == [
        "log.csv, column loadcell_fz: grf.unknown.unit is '%BW': converting it to newtons "
        "needs the subject's body mass, and subject P01 has none; give it its weight_kg (PATCH "
        "/api/v1/subjects/{id}, or --weight-kg with import-trials --create-subject), or use "
        'grf.unknown.unit = "raw" (offline, only the GRF\'s shape matters)'
    ]
    # A dry run for a subject that does not exist yet checks the shape, not the mass.
    unknown = read(text, toml, subject="P01", subject_known=False)
    assert unknown.problems == ()
    negative = read(text, with_mapping(('unit = "N"', 'unit = "%BW"')), subject_known=False)
    (problem,) = messages(negative.problems)
    shown = np.array([float(line.split(",")[5]) for line in text.split("\n")[1:-1]])
    assert f"(1st percentile {np.percentile(-shown, 1):.4g} %BW, 99th percentile" in problem
    assert "set grf.unknown.sign = 1" in problem  # the mapping's sign is -1: flip it back
