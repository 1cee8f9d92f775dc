"""Sample-rate detection and resampling onto a uniform grid (``docs/import.md``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from ..trial import FloatArray, ModeArray
from ..trialio.validate import _rounding_allowance_s
from .transforms import TIME_UNITS

_Samples = TypeVar("_Samples", FloatArray, ModeArray)

#: An interval this many median intervals long or more counts as dropped samples.
GAP_FACTOR = 1.5
#: The sample rates of gait recordings (Hz). Below 20 Hz gait's content (below ~10 Hz, the
#: velocity filter's envelope in ``core/types.py``) aliases, and the 12 Hz velocity filter
#: is capped below its cut-off (0.9 x Nyquist, ``core/signals.py``); above 5 kHz no gait
#: sensor records (force plates 1-2 kHz), and a 5 kHz trial already spends the server's
#: 5 000 000-sample import budget in 17 min. The range spans 250x, less than the 1000x
#: between s, ms, us and ns: a time unit mistaken by one step always leaves it.
MIN_SAMPLE_RATE_HZ = 20.0
MAX_SAMPLE_RATE_HZ = 5000.0
#: A trial shorter than one stride (about 1 s) holds no gait event; one longer than a day
#: is a time unit or column mistake.
MIN_DURATION_S = 1.0
MAX_DURATION_S = 24 * 3600.0


@dataclass(frozen=True, slots=True)
class TimeProblem:
    """A problem at sample ``row`` (0-based) of the time column."""

    row: int
    message: str


@dataclass(frozen=True, slots=True)
class Timing:
    """What the time column says about the sampling.

    Attributes
    ----------
    sample_rate_hz
        Detected rate, 1 / mean interval of the intervals that are not gaps (samples / time):
        unbiased for coarse time stamps, whose median is a rounded interval (300 Hz in ms:
        intervals 3, 3 and 4 ms, median 3 ms, mean 3.33 ms).
    jitter
        Largest deviation of an interval from the mean interval, as a fraction of it.
    regular
        True when every interval is within the tolerance (plus the rounding allowance of
        ``docs/trial-format.md`` rule 7) of the mean: no resampling needed.
    problems
        Time going backwards or repeating, gaps longer than the limit.
    """

    sample_rate_hz: float
    jitter: float
    regular: bool
    problems: tuple[TimeProblem, ...]


def analyse_time(
    time_s: FloatArray, *, tolerance: float, max_gap_s: float, lines: list[int]
) -> Timing:
    """Detect the sample rate of ``time_s`` and find what would stop resampling.

    Parameters
    ----------
    time_s
        Sample times in seconds (finite), at least 2.
    tolerance
        Allowed interval deviation from the mean interval, as a fraction of it.
    max_gap_s
        Longest interval bridged by interpolation when samples were dropped.
    lines
        File line of each sample, for messages.
    """
    dt = np.diff(time_s)
    problems: list[TimeProblem] = []
    for k in np.flatnonzero(dt <= 0):
        row = int(k) + 1
        what = (
            "repeats the time of the previous sample"
            if dt[k] == 0
            else f"goes backwards from {time_s[row - 1]:.6g} s"
        )
        problems.append(
            TimeProblem(
                row,
                f"time {time_s[row]:.6g} s {what} (line {lines[row - 1]}); "
                "times must increase strictly",
            )
        )
    positive = dt[dt > 0]
    if not len(positive):
        return Timing(math.nan, math.nan, False, tuple(problems))
    dt0 = float(np.median(positive))
    for k in np.flatnonzero((dt > GAP_FACTOR * dt0) & (dt > max_gap_s)):
        row = int(k) + 1
        missing = round(float(dt[k]) / dt0) - 1
        problems.append(
            TimeProblem(
                row,
                f"gap of {dt[k]:.6g} s after line {lines[row - 1]} (about {missing} missing "
                f"samples), longer than time.max_gap_s = {max_gap_s:g} s",
            )
        )
    # The median finds the gaps; the rate is the mean of the rest (count / duration).
    steady = positive[positive < GAP_FACTOR * dt0]
    mean_dt = float(np.mean(steady)) if len(steady) else dt0
    jitter = float(np.max(np.abs(positive - mean_dt)) / mean_dt)
    allowed = tolerance * mean_dt
    if not problems:
        allowed += _rounding_allowance_s(time_s)
    regular = not problems and bool(np.all(np.abs(dt - mean_dt) <= allowed * (1 + 1e-9)))
    return Timing(1.0 / mean_dt, jitter, regular, tuple(problems))


def _hz(rate_hz: float) -> str:
    """A rate with its SI prefix: 250 kHz, 0.25 Hz."""
    for factor, prefix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
        if rate_hz >= factor:
            return f"{rate_hz / factor:.3g} {prefix}Hz"
    return f"{rate_hz:.3g} Hz"


def rate_bounds() -> str:
    """The plausible sample rates, as a text for messages."""
    return f"{_hz(MIN_SAMPLE_RATE_HZ)} to {_hz(MAX_SAMPLE_RATE_HZ)}"


def rate_problem(rate_hz: float, unit: str) -> str | None:
    """A detected rate no gait recording has, and the ``time.unit`` that would fit.

    ``unit`` is the time column's: its stamps are ``1 / rate_hz`` seconds apart.
    """
    if MIN_SAMPLE_RATE_HZ <= rate_hz <= MAX_SAMPLE_RATE_HZ:
        return None
    interval = 1.0 / rate_hz / TIME_UNITS[unit]
    what = "faster" if rate_hz > MAX_SAMPLE_RATE_HZ else "slower"
    head = (
        f"the samples are {interval:.3g} {unit} apart ({_hz(rate_hz)}), {what} than any "
        f"gait recording ({rate_bounds()})"
    )
    for other, factor in TIME_UNITS.items():
        if MIN_SAMPLE_RATE_HZ <= rate_hz * TIME_UNITS[unit] / factor <= MAX_SAMPLE_RATE_HZ:
            return f"{head}: is time.unit {other!r} rather than {unit!r}?"
    return f"{head}: is time.column the time, and time.unit its unit?"


def duration_problem(time_s: FloatArray, lines: list[int]) -> str | None:
    """A recording shorter than a stride or longer than a day (``MIN/MAX_DURATION_S``)."""
    duration_s = float(time_s[-1] - time_s[0])
    span = f"the recording lasts {duration_s:.3g} s (lines {lines[0]}-{lines[-1]})"
    if duration_s < MIN_DURATION_S:
        return (
            f"{span}, less than one stride ({MIN_DURATION_S:g} s): no gait event can be found "
            "in it; import a longer recording (or check time.unit)"
        )
    if duration_s > MAX_DURATION_S:
        return f"{span}, more than {MAX_DURATION_S / 3600:g} h: check time.unit and time.column"
    return None


def uniform_grid(t0_s: float, t_last_s: float, sample_rate_hz: float) -> FloatArray:
    """Times ``t0 + k / rate`` for every k that does not pass ``t_last``."""
    n = int(math.floor((t_last_s - t0_s) * sample_rate_hz + 1e-9)) + 1
    return t0_s + np.arange(max(n, 1), dtype=np.float64) / sample_rate_hz


def resample_linear(time_s: FloatArray, values: FloatArray, grid_s: FloatArray) -> FloatArray:
    """Linear interpolation of ``values`` (sampled at increasing ``time_s``) at ``grid_s``."""
    return np.interp(grid_s, time_s, values)


def resample_hold(time_s: FloatArray, values: _Samples, grid_s: FloatArray) -> _Samples:
    """Previous-sample hold: each grid time takes the last sample at or before it."""
    index = np.searchsorted(time_s, grid_s, side="right") - 1
    return values[np.clip(index, 0, len(values) - 1)]
