"""Sample-rate detection and resampling onto a uniform grid (``docs/import.md``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from ..trial import FloatArray, ModeArray
from ..trialio.validate import _rounding_allowance_s

_Samples = TypeVar("_Samples", FloatArray, ModeArray)

#: An interval this many median intervals long or more counts as dropped samples.
GAP_FACTOR = 1.5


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
