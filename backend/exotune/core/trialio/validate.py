"""Check a trial's values: numbers, modes, the thigh-angle range, regular time stamps.

Each check returns the earliest problem as a :class:`_Problem` (row and column), so
the reader can report the first one in the file over all columns.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..trial import FloatArray, ModeArray
from .errors import TrialFormatError
from .schema import (
    _MODE_CODE_OF_NAME,
    _MODE_NAMES,
    _NUMBER_RE,
    COLUMNS,
    LEGS,
    MAX_SAMPLE_RATE_TOLERANCE,
    MODE_COLUMNS,
    REQUIRED_COLUMNS,
    ROUNDING_MAX_FRACTION,
    SAMPLE_RATE_AGREEMENT,
    THIGH_ANGLE_RANGE_DEG,
)

_MAX_RESOLUTION_DECIMALS = 9


def column_names_problem(
    columns: Sequence[str], *, container: str, hint: Callable[[str], str] | None = None
) -> tuple[str, str] | None:
    """The first problem with a trial's column names, as (message, column), or None.

    Checked column by column, in order: every name must be given and be a trial column, and
    none may appear twice; then the required ones must be there. ``container`` says where the
    names are ("the header", "the file"); ``hint`` gives the reader's own explanation of an
    unknown name when it has one (a pandas index, the wrong delimiter); else the case and
    spelling hints are given.
    """
    allowed = ", ".join(COLUMNS)
    for position, column in enumerate(columns, start=1):
        if not column:
            return f"column {position} of {container} has no name; allowed columns: {allowed}", ""
        if column not in COLUMNS:
            because = hint(column) if hint else ""
            if because:
                pass  # the reader knows why
            elif column.lower() in COLUMNS:
                because = f"; did you mean {column.lower()!r}? (names are case-sensitive)"
            elif close := difflib.get_close_matches(column, COLUMNS, n=1):
                because = f"; did you mean {close[0]!r}?"
            return f"unknown column {column!r}{because}; allowed columns: {allowed}", column
        first = columns.index(column) + 1
        if first < position:
            return (
                f"column {column!r} appears twice in {container} (columns {first} and {position})",
                column,
            )
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        return (
            f"missing required column(s) {', '.join(missing)}; "
            f"{container} must contain {', '.join(REQUIRED_COLUMNS)}",
            missing[0],
        )
    return None


@dataclass(frozen=True, slots=True)
class _Problem:
    """A problem at one sample, so the earliest one over all columns can be reported."""

    row: int
    column: str | None
    message: str


def _convert_columns(
    texts: Mapping[str, Sequence[str]],
) -> tuple[dict[str, FloatArray], dict[str, ModeArray], _Problem | None]:
    """Convert every column to floats or mode codes; report the earliest problem."""
    floats: dict[str, FloatArray] = {}
    modes: dict[str, ModeArray] = {}
    problems: list[_Problem] = []
    for column, values in texts.items():
        if column in MODE_COLUMNS:
            codes = [_MODE_CODE_OF_NAME.get(v.strip(), -2) for v in values]
            if -2 in codes:
                row = codes.index(-2)
                problems.append(
                    _Problem(
                        row,
                        column,
                        f"unknown mode {values[row].strip()!r}; allowed: "
                        f"{', '.join(_MODE_NAMES)} (or blank for unlabelled)",
                    )
                )
            else:
                modes[column] = np.array(codes, dtype=np.int8)
            continue
        try:
            if "_" in "".join(values):  # float() accepts '1_000'; a CSV should not
                raise ValueError
            floats[column] = np.array(values, dtype=np.float64)
        except ValueError:
            problems.append(_first_non_number(column, values))
    return floats, modes, min(problems, key=lambda p: p.row, default=None)


def _first_non_number(column: str, values: Sequence[str]) -> _Problem:
    """Find the value numpy refused (the slow path, only run on failure)."""
    for row, value in enumerate(values):
        stripped = value.strip()
        if not stripped:
            return _Problem(row, column, f"empty value; {column} must be a number")
        try:
            if "_" in stripped:
                raise ValueError(stripped)
            np.array([value], dtype=np.float64)
        except ValueError:
            return _Problem(row, column, f"value {stripped!r} is not a number")
    return _Problem(0, column, "the column holds values that are not numbers")  # pragma: no cover


def _check_values(
    floats: Mapping[str, FloatArray], texts: Mapping[str, Sequence[str]]
) -> _Problem | None:
    """Check finiteness of every numeric column and the thigh angle range."""
    problems: list[_Problem] = []
    for column, values in floats.items():
        bad = np.flatnonzero(~np.isfinite(values))
        if len(bad):
            row = int(bad[0])
            problems.append(
                _Problem(
                    row, column, f"value {texts[column][row].strip()!r} is not a finite number"
                )
            )
    low, high = THIGH_ANGLE_RANGE_DEG
    angle = floats["thigh_angle_deg"]
    outside = np.flatnonzero((angle < low) | (angle > high))
    if len(outside):
        row = int(outside[0])
        problems.append(
            _Problem(
                row,
                "thigh_angle_deg",
                f"thigh angle {texts['thigh_angle_deg'][row].strip()} deg is outside the "
                f"plausible range [{low:g}, {high:g}] deg (is it in radians?)",
            )
        )
    return min(problems, key=lambda p: p.row, default=None)


def _time_resolution_s(time_s: FloatArray) -> float:
    """Return the coarsest power-of-ten grid (1 s ... 1 ns) all times lie on, or 0."""
    for decimals in range(_MAX_RESOLUTION_DECIMALS + 1):
        with np.errstate(over="ignore", invalid="ignore"):  # times near 1e308: no grid
            scaled = time_s * 10.0**decimals
            off_grid = np.abs(scaled - np.rint(scaled))
        if np.all(off_grid <= 1e-3):
            return float(10.0**-decimals)
    return 0.0


def _rounding_allowance_s(time_s: FloatArray) -> float:
    """Return the extra interval deviation allowed for rounded time stamps.

    Parameters
    ----------
    time_s
        Strictly increasing sample times.

    Returns
    -------
    float
        The time resolution ``q`` of ``time_s`` when ``q`` is at most a quarter
        of the median interval, else 0.

    Notes
    -----
    Time stamps rounded to a resolution ``q`` each err by up to ``q / 2``, so an
    interval errs by up to ``q``: a 60 Hz file with times in ms has intervals
    alternating 0.017/0.016 s, 6 % apart, although the recording was regular.
    A resolution coarser than a quarter interval is not rounding but a grid the
    samples sit on exactly (100 Hz with times in 0.01 s), and earns no allowance.
    """
    dt0 = float(np.median(np.diff(time_s)))
    resolution_s = _time_resolution_s(time_s)
    return resolution_s if resolution_s <= ROUNDING_MAX_FRACTION * dt0 else 0.0


def _check_time(
    time_s: FloatArray, texts: Sequence[str], linenos: list[int], tolerance: float
) -> _Problem | None:
    """Check that time increases strictly and regularly."""
    with np.errstate(over="ignore"):  # an interval beyond float64 is refused below
        dt = np.diff(time_s)
    not_increasing = np.flatnonzero(dt <= 0)
    if len(not_increasing):
        row = int(not_increasing[0]) + 1
        now, before = texts[row].strip(), texts[row - 1].strip()
        if dt[row - 1] == 0:
            what = f"time {now} s repeats the time of the previous sample (line {linenos[row - 1]})"
        else:
            what = f"time goes backwards: {now} s after {before} s (line {linenos[row - 1]})"
        return _Problem(row, "time_s", f"{what}; times must be strictly increasing")
    overflow = np.flatnonzero(~np.isfinite(dt))
    if len(overflow):
        row = int(overflow[0]) + 1
        return _Problem(
            row,
            "time_s",
            f"time {texts[row].strip()} s is too far from the previous sample's time "
            "(the interval overflows a float64)",
        )
    dt0 = float(np.median(dt))
    if not np.isfinite(1.0 / dt0):
        return _Problem(
            1, "time_s", f"the median sample interval {dt0:g} s is too small to give a sample rate"
        )
    allowed = tolerance * dt0 + _rounding_allowance_s(time_s)
    irregular = np.flatnonzero(np.abs(dt - dt0) > allowed * (1 + 1e-9))
    if len(irregular):
        row = int(irregular[0]) + 1
        interval = float(dt[row - 1])
        ratio = interval / dt0
        hint = (
            "are samples missing?"
            if ratio >= 1.5
            else "is there an extra sample?"
            if ratio <= 0.5
            else "is the sampling clock irregular?"
        )
        return _Problem(
            row,
            "time_s",
            f"irregular sampling: the interval from the previous sample (line "
            f"{linenos[row - 1]}) is {interval:.6g} s but the median interval is "
            f"{dt0:.6g} s, more than {allowed:.3g} s apart "
            f"(sample_rate_tolerance={tolerance:g}); {hint}",
        )
    return None


def metadata_value_problem(key: str, value: str) -> str | None:
    """What is wrong with a metadata value the format checks (None when it is right)."""
    number = float(value) if _NUMBER_RE.fullmatch(value) else math.nan
    if key == "sample_rate_hz" and not (math.isfinite(number) and number > 0):
        return f"sample_rate_hz must be a positive number of Hz, got {value!r}"
    if key == "leg" and value not in LEGS:
        return f"leg must be 'left' or 'right', got {value!r}"
    if key == "sample_rate_tolerance" and not 0 <= number <= MAX_SAMPLE_RATE_TOLERANCE:
        return (
            f"sample_rate_tolerance must be a number from 0 to {MAX_SAMPLE_RATE_TOLERANCE:g} "
            f"(a fraction of the sample interval), got {value!r}"
        )
    return None


def declared_tolerance(tolerance: float, metadata: Mapping[str, str]) -> float:
    """The tolerance of the time check: the caller's, or the wider one the file declares."""
    declared = metadata.get("sample_rate_tolerance")
    return tolerance if declared is None else max(tolerance, float(declared))


def needed_tolerance(time_s: FloatArray) -> float:
    """The narrowest ``sample_rate_tolerance`` that admits these (increasing) time stamps."""
    dt = np.diff(time_s)
    if not len(dt):
        return 0.0
    dt0 = float(np.median(dt))
    return float(np.max(np.abs(dt - dt0)) / dt0) if dt0 > 0 else math.inf


def _check_declared_rate(declared: str, time_s: FloatArray, name: str, lineno: int) -> None:
    """Compare ``sample_rate_hz`` with the mean rate over the whole trial."""
    rate_hz = float(declared)
    measured_s = float(time_s[-1] - time_s[0])
    expected_s = (len(time_s) - 1) / rate_hz
    allowed_s = SAMPLE_RATE_AGREEMENT * expected_s + _rounding_allowance_s(time_s)
    if not np.isfinite(expected_s) or abs(measured_s - expected_s) > allowed_s:
        measured_hz = (len(time_s) - 1) / measured_s
        raise TrialFormatError(
            f"sample_rate_hz is {declared} but the samples are {measured_hz:.4g} Hz "
            f"({len(time_s)} samples over {measured_s:.6g} s), more than "
            f"{SAMPLE_RATE_AGREEMENT:.0%} apart",
            path=name,
            line=lineno,
        )
