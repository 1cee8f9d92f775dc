"""Causal signal conditioning shared by the offline detectors and the device.

Everything here is causal: the value at sample *k* depends on samples ≤ *k*
only, so replaying a recorded trial offline gives the same numbers the
exoskeleton computes online (ARCHITECTURE 2.1).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import numpy.typing as npt
from scipy import signal

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


@lru_cache(maxsize=64)
def velocity_filter(sample_rate_hz: float, cutoff_hz: float) -> tuple[FloatArray, FloatArray]:
    """Return ``(b, a)`` of the causal 2nd-order Butterworth low-pass used on θ̇.

    The filter is designed from the sample rate, so its response in real time
    units is the same at every rate. The cut-off is capped just below Nyquist.
    """
    nyquist = sample_rate_hz / 2.0
    cutoff = min(cutoff_hz, 0.9 * nyquist)
    b, a = signal.butter(2, cutoff, btype="low", fs=sample_rate_hz)
    return np.asarray(b, dtype=np.float64), np.asarray(a, dtype=np.float64)


def butterworth_delay_s(sample_rate_hz: float, cutoff_hz: float) -> float:
    """Low-frequency group delay of the 2nd-order Butterworth of :func:`velocity_filter`."""
    cutoff = min(cutoff_hz, 0.9 * sample_rate_hz / 2.0)
    return float(np.sqrt(2.0) / (2.0 * np.pi * cutoff))


def causal_derivative(x: FloatArray, sample_rate_hz: float, cutoff_hz: float) -> FloatArray:
    """Backward difference (first one 0) times the rate, then the causal Butterworth low-pass."""
    diff = np.empty_like(x, dtype=np.float64)
    if len(diff) == 0:
        return diff
    diff[0] = 0.0
    np.subtract(x[1:], x[:-1], out=diff[1:])
    diff *= sample_rate_hz
    b, a = velocity_filter(sample_rate_hz, cutoff_hz)
    return np.asarray(signal.lfilter(b, a, diff), dtype=np.float64)


def thigh_velocity(
    thigh_angle_deg: FloatArray, sample_rate_hz: float, cutoff_hz: float
) -> FloatArray:
    """Estimate θ̇ (deg/s) causally: backward difference, then a Butterworth low-pass.

    Parameters
    ----------
    thigh_angle_deg
        Thigh angle samples, uniformly sampled.
    sample_rate_hz
        Sample rate of ``thigh_angle_deg``.
    cutoff_hz
        Low-pass cut-off; see :func:`velocity_filter`.

    Notes
    -----
    The first difference is taken as 0 (the filter starts at rest). The
    2nd-order Butterworth at 12 Hz delays θ̇ by about 19 ms; the MHF detector
    fires when the delayed θ̇ predicts the peak within that delay
    (``DetectorConfig.lead_s``), which cancels the lag at any peak curvature.
    """
    return causal_derivative(thigh_angle_deg, sample_rate_hz, cutoff_hz)


def hysteresis_state(x: FloatArray, on: float, off: float) -> BoolArray:
    """Two-level comparator: True from ``x >= on`` until ``x <= off`` (``off < on``).

    The state before the first sample is ``x[0] >= on``. Vectorized: each
    sample either sets the state (above ``on`` / below ``off``) or keeps the
    last set one.
    """
    n = len(x)
    if n == 0:
        return np.zeros(0, dtype=np.bool_)
    setting = (x >= on) | (x <= off)
    last_set = np.where(setting, np.arange(n), -1)
    np.maximum.accumulate(last_set, out=last_set)
    state = np.empty(n, dtype=np.bool_)
    known = last_set >= 0
    state[known] = x[last_set[known]] >= on
    state[~known] = bool(x[0] >= on)
    return state


def rising_edges(state: BoolArray) -> npt.NDArray[np.int64]:
    """Indices where a boolean state turns from False to True."""
    if len(state) < 2:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(~state[:-1] & state[1:]).astype(np.int64) + 1
