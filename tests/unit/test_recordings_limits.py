"""What a recording's transforms may make of it: a rate gait is recorded at, a trial of at
least a stride and at most a day, a GRF that survives float32 (security review, session 10).

Each case stored silently wrong data before: epoch seconds read as ms (a 10 ms trial at
250 kHz), a ms log read as s (0.25 Hz), a GRF scaled to 1e-300 (stored as zeros, then every
evaluation of it refused), a GRF beyond float64 (NaN, only a warning). The files are shaped
like a powered knee-ankle prosthesis's logs made from the REAL OpenSim walk
(tests/prosthesis_logs.py).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from exotune.core.recordings import FileResult, MappingError, load_mapping, read_recording
from exotune.core.recordings.timing import (
    MAX_SAMPLE_RATE_HZ,
    MIN_SAMPLE_RATE_HZ,
    TIME_UNITS,
    duration_problem,
)
from prosthesis_logs import EPOCH_S, MAPPING_TOML, opensim_walk, prosthesis_log


@pytest.fixture(scope="module")
def log_text() -> str:
    return prosthesis_log(opensim_walk()).text


def read(text: str, toml: str = MAPPING_TOML, **kwargs: Any) -> FileResult:
    return read_recording(text.encode(), name="log.csv", mapping=load_mapping(toml), **kwargs)


def changed(*changes: tuple[str, str]) -> str:
    toml = MAPPING_TOML
    for old, new in changes:
        assert old in toml
        toml = toml.replace(old, new, 1)
    return toml


def in_ms(text: str) -> str:
    """The log with its stamps in milliseconds from the epoch offset (a ms logger)."""
    lines = text.rstrip("\n").split("\n")
    out = [lines[0]]
    for line in lines[1:]:
        fields = line.split(",")
        fields[0] = f"{(float(fields[0]) - EPOCH_S) * 1000:.3f}"
        out.append(",".join(fields))
    return "\n".join(out) + "\n"


def test_the_rate_range_is_narrower_than_one_time_unit_step() -> None:
    # Every s/ms/us/ns mistake multiplies the rate by at least 1000: it always leaves the range.
    assert MAX_SAMPLE_RATE_HZ / MIN_SAMPLE_RATE_HZ < min(
        a / b for a in TIME_UNITS.values() for b in TIME_UNITS.values() if a > b
    )


@pytest.mark.parametrize(
    ("unit", "message"),
    [
        ("ms", "the samples are 0.004 ms apart (250 kHz), faster than any gait recording "
         "(20 Hz to 5 kHz): is time.unit 's' rather than 'ms'?"),
        ("us", "the samples are 0.004 us apart (250 MHz), faster than any gait recording "
         "(20 Hz to 5 kHz): is time.unit 's' rather than 'us'?"),
        ("ns", "the samples are 0.004 ns apart (250 GHz), faster than any gait recording "
         "(20 Hz to 5 kHz): is time.unit 's' rather than 'ns'?"),
    ],
)  # fmt: skip
def test_epoch_seconds_read_in_a_smaller_unit_are_refused(
    log_text: str, unit: str, message: str
) -> None:
    result = read(log_text, changed(('unit = "s" ', f'unit = "{unit}" ')))
    assert result.trial is None
    assert [str(p) for p in result.problems] == [f"log.csv, column timestamp: {message}"]


def test_a_millisecond_log_read_as_seconds_is_refused(log_text: str) -> None:
    ms = in_ms(log_text)
    assert read(ms, changed(('unit = "s" ', 'unit = "ms" '))).ok
    result = read(ms)
    assert [str(p) for p in result.problems] == [
        "log.csv, column timestamp: the samples are 4 s apart (0.25 Hz), slower than any gait "
        "recording (20 Hz to 5 kHz): is time.unit 'ms' rather than 's'?"
    ]


def test_a_time_column_no_unit_fits_says_so(log_text: str) -> None:
    lines = log_text.rstrip("\n").split("\n")
    counter = [lines[0]] + [
        ",".join([f"{k * 1e-4:.4f}", *line.split(",")[1:]]) for k, line in enumerate(lines[1:])
    ]
    result = read("\n".join(counter) + "\n", changed(('unit = "s" ', 'unit = "ms" ')))
    assert [str(p) for p in result.problems] == [
        "log.csv, column timestamp: the samples are 0.0001 ms apart (10 MHz), faster than any "
        "gait recording (20 Hz to 5 kHz): is time.column the time, and time.unit its unit?"
    ]


def test_a_given_sample_rate_outside_gait_rates_is_a_mapping_error() -> None:
    toml = MAPPING_TOML.replace('column = "timestamp"\n', "sample_rate_hz = 250000\n", 1)
    with pytest.raises(MappingError) as info:
        load_mapping(toml)
    assert str(info.value) == (
        "mapping key 'time.sample_rate_hz': must be a rate gait is recorded at (20 Hz to "
        "5 kHz), got 250000 Hz"
    )
    assert load_mapping(toml.replace("250000", "250")).sample_rate_hz == 250


def test_a_recording_shorter_than_a_stride_is_refused(log_text: str) -> None:
    short = "\n".join(log_text.split("\n")[:201]) + "\n"  # 200 samples at 250 Hz: 0.8 s
    result = read(short)
    assert [str(p) for p in result.problems] == [
        "log.csv, column timestamp: the recording lasts 0.796 s (lines 2-201), less than one "
        "stride (1 s): no gait event can be found in it; import a longer recording (or check "
        "time.unit)"
    ]
    given = MAPPING_TOML.replace('column = "timestamp"\n', "sample_rate_hz = 250\n", 1)
    assert [str(p) for p in read(short, given).problems] == [
        "log.csv: the recording lasts 0.796 s (lines 2-201), less than one stride (1 s): no "
        "gait event can be found in it; import a longer recording (or check time.unit)"
    ]


def test_a_recording_longer_than_a_day_is_refused() -> None:
    assert duration_problem(np.array([0.0, 86_400.0]), [2, 3]) is None
    assert duration_problem(np.array([0.0, 90_000.0]), [2, 3]) == (
        "the recording lasts 9e+04 s (lines 2-3), more than 24 h: check time.unit and time.column"
    )


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (("scale = 1e-50", "grf.unknown.scale"), "must be within 1e-09 to 1e+09"),
        (("scale = 1e308", "grf.unknown.scale"), "must be within 1e-09 to 1e+09"),
        (("offset = -1e300", "grf.unknown.offset"), "must be within ±1e+10"),
    ],
)
def test_grf_scale_and_offset_beyond_sane_bounds_name_the_key(
    change: tuple[str, str], message: str
) -> None:
    line, key = change
    with pytest.raises(MappingError) as info:
        load_mapping(changed(('unit = "N"', f'unit = "N"\n{line}')))
    assert info.value.key == key
    assert message in str(info.value)


@pytest.mark.parametrize("mass_kg", [1e-300, 1e-40])
def test_a_grf_in_body_weight_that_float32_makes_zero_is_refused(
    log_text: str, mass_kg: float
) -> None:
    result = read(log_text, changed(('unit = "N"', 'unit = "%BW"')), body_mass_kg=mass_kg)
    assert result.trial is None
    (problem,) = [str(p) for p in result.problems]
    assert problem.startswith(
        "log.csv, column loadcell_fz: the GRF becomes 0 after unit %BW of a body mass of "
        f"{mass_kg:g} kg: its largest |value| is "
    )
    assert problem.endswith(
        "samples are stored as float32, which is 0 or denormal below 1.18e-38: check "
        "grf.unknown.scale, grf.unknown.unit and the subject's weight_kg"
    )
    assert read(log_text, changed(('unit = "N"', 'unit = "%BW"')), body_mass_kg=72.6).ok


def test_a_grf_beyond_float32_is_an_error_not_a_warning(log_text: str) -> None:
    lines = log_text.split("\n")
    fields = lines[5].split(",")
    fields[5] = "-1e300"  # compression-negative: sign -1 makes it 1e300, then ×1e9: inf
    lines[5] = ",".join(fields)
    result = read("\n".join(lines), changed(('unit = "N"', 'unit = "N"\nscale = 1e9')))
    assert result.trial is None
    assert not result.warnings
    assert [str(p) for p in result.problems] == [
        "log.csv, line 6, column loadcell_fz: the GRF is inf after grf.unknown.scale = 1e+09, "
        "unit N, beyond the float32 range (±3.4e+38) samples are stored in: check "
        "grf.unknown.scale and grf.unknown.unit"
    ]
    fields[5] = "-1e30"  # finite, but 1e39 N is beyond float32
    lines[5] = ",".join(fields)
    result = read("\n".join(lines), changed(('unit = "N"', 'unit = "N"\nscale = 1e9')))
    assert [p.line for p in result.problems] == [6]
    assert "beyond the float32 range" in result.problems[0].message


def test_a_grf_whose_offset_drowns_its_shape_in_float32_is_refused(log_text: str) -> None:
    result = read(log_text, changed(('unit = "N"', 'unit = "N"\noffset = 1e8')))
    (problem,) = [str(p) for p in result.problems]
    assert "the GRF loses its shape when stored as float32 after grf.unknown.offset = 1e+08" in (
        problem
    )
    assert problem.endswith("check grf.unknown.offset (its zero)")
