"""Plausibility checks of a recording's converted channels, before anything is stored.

A file whose values are all numbers can still be wrong in ways that only show later, in
``evaluate`` or tuning: a load cell negative in compression, radians read as degrees, a
sensor stuck on one value, a column that is noise. Each check here looks at one channel
(or the time stamps) and returns :class:`Finding` s: an **error** blocks the import (the
method would give wrong events), a **warning** is reported with the file and stores it.
The table of checks, what each says and what to change is in ``docs/import.md``.

A mapping may switch a check off by name (``checks.ignore``) when the recording is right
and the check is not (a standing-only trial has a thigh angle within ±3 deg).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..signals import hysteresis_state, rising_edges
from ..trial import FloatArray
from ..types import DetectorConfig

#: Every check a mapping can switch off (``checks.ignore``), and whether it is an error.
CHECKS: dict[str, bool] = {
    "grf_negative": True,
    "grf_noise": True,
    "grf_unloaded": False,
    "angle_radians": True,
    "flat": True,
    "stuck": False,
    "rate_drift": False,
}
#: An angle in degrees whose largest |value| is below this looks like radians (π and a bit).
RADIAN_MAX_ABS = 3.2
#: A GRF whose 1st percentile is below minus this many times its 99th (or 0) is negative.
NEGATIVE_RATIO = 2.0
#: A GRF whose 1st-99th percentile range is at most this many noise levels is noise.
NOISE_RANGE = 10.0
#: A run of one repeated value this long (s) and at least this many samples looks stuck.
STUCK_MIN_S = 1.0
STUCK_MIN_SAMPLES = 20
#: The rate of windows of this length (s) is compared; a drift beyond the fraction warns.
DRIFT_WINDOW_S = 2.0
DRIFT_MIN_INTERVALS = 10
DRIFT_FRACTION = 0.02
#: Intervals longer than this many median intervals are gaps (as in .timing).
_GAP_FACTOR = 1.5
#: Samples are stored as float32 (``docs/trial-format.md``, the server's chunks): its largest
#: number, and its smallest normal one (below it precision drains away, then the value is 0).
FLOAT32_MAX = float(np.finfo(np.float32).max)
FLOAT32_TINY = float(np.finfo(np.float32).tiny)
#: The float32 GRF may differ from the converted one by at most this fraction of its range.
FLOAT32_SHAPE_TOLERANCE = 1e-3


@dataclass(frozen=True, slots=True)
class Finding:
    """What one check found in one channel: at ``row`` (0-based sample) or the whole column."""

    check: str
    error: bool
    row: int | None
    message: str


def noise_level(values: FloatArray) -> float:
    """Robust noise level of a signal: the MAD of its sample-to-sample differences, as a σ.

    A smooth signal sampled fast changes little between samples, so the differences are
    mostly its noise (√2 σ for white noise); the median ignores the fast edges.
    """
    if len(values) < 3:
        return 0.0
    d = np.diff(values)
    return float(1.4826 * np.median(np.abs(d - np.median(d))) / math.sqrt(2.0))


def flat(values: FloatArray, texts: Sequence[str]) -> Finding | None:
    """Error: the column holds one value on every sample (no motion, no loading)."""
    if len(values) and np.all(values == values[0]):
        return Finding(
            "flat",
            True,
            None,
            f"the column holds one value ({texts[0].strip()}) on every sample: is it the "
            "right column, and was the sensor connected?",
        )
    return None


def radians_in_degrees(raw: FloatArray, key: str, unit: str) -> Finding | None:
    """Error: an angle read as degrees whose every value is within ±π: it is radians."""
    if unit != "deg" or not len(raw):
        return None
    largest = float(np.max(np.abs(raw)))
    if largest >= RADIAN_MAX_ABS:
        return None
    return Finding(
        "angle_radians",
        True,
        None,
        f"the thigh angle read in degrees never goes beyond ±{RADIAN_MAX_ABS:g} (largest "
        f'|value| {largest:.3g}): it looks like radians; set {key}.unit = "rad"',
    )


def stuck(
    values: FloatArray,
    time_s: FloatArray,
    texts: Sequence[str],
    linenos: Sequence[int],
    *,
    resting: float | None = None,
) -> Finding | None:
    """Warning: one value repeated for at least :data:`STUCK_MIN_S` (a sensor that froze).

    ``resting``: a value that may repeat (a GRF at its unloaded minimum during a swing or
    while seated); runs of it are not stuck.
    """
    n = len(values)
    if n < STUCK_MIN_SAMPLES:
        return None
    change = np.flatnonzero(values[1:] != values[:-1]) + 1
    starts = np.concatenate(([0], change))
    stops = np.concatenate((change, [n]))
    lengths = stops - starts
    durations = time_s[stops - 1] - time_s[starts]
    long = (lengths >= STUCK_MIN_SAMPLES) & (durations >= STUCK_MIN_S)
    if resting is not None:
        long &= values[starts] != resting
    runs = np.flatnonzero(long)
    if not len(runs):
        return None
    worst = int(runs[np.argmax(durations[runs])])
    start, stop = int(starts[worst]), int(stops[worst])
    more = f", and {len(runs) - 1} more such stretch(es)" if len(runs) > 1 else ""
    return Finding(
        "stuck",
        False,
        start,
        f"the value {texts[start].strip()} repeats on {stop - start} samples "
        f"({float(durations[worst]):.3g} s, lines {linenos[start]}-{linenos[stop - 1]}){more}: "
        "is the sensor stuck there? (the samples are imported as they are)",
    )


def grf(
    values: FloatArray,
    key: str,
    unit: str,
    sign: float,
    *,
    flag: bool = False,
    config: DetectorConfig | None = None,
) -> Finding | None:
    """The GRF's shape: compression-negative (error), noise only (error), never loaded (warning).

    Heel strikes are found where the GRF rises through a fraction of its own 95th
    percentile (:func:`~exotune.core.events.detect_events`): the GRF must be positive when
    loaded, near zero when not, and rise above its noise. ``unit``: the values' unit as
    shown (``N``, ``%BW``; ``raw`` or empty: none). ``flag``: a loaded flag (0/1), only
    checked for a loaded phase.
    """
    cfg = config or DetectorConfig()
    low, high = (float(v) for v in np.percentile(values, [1, 99]))
    shown = f" {unit}" if unit in ("N", "%BW") else ""
    if flag:
        return _unloaded(values, key, shown, cfg)
    if low < 0 and -low > NEGATIVE_RATIO * max(high, 0.0):
        return Finding(
            "grf_negative",
            True,
            None,
            f"the GRF is mostly negative (1st percentile {low:.4g}{shown}, 99th percentile "
            f"{high:.4g}{shown}): it looks compression-negative; set {key}.sign = {-int(sign)} "
            f"(or, if it does rise when loaded, correct its zero with {key}.offset)",
        )
    noise = noise_level(values)
    if high - low <= NOISE_RANGE * noise:
        return Finding(
            "grf_noise",
            True,
            None,
            f"the GRF never rises above its noise (1st to 99th percentile {low:.4g} to "
            f"{high:.4g}{shown}, noise about {noise:.3g}): is {key}.column the force under "
            "the foot?",
        )
    return _unloaded(values, key, shown, cfg)


def grf_storable(
    values: FloatArray,
    key: str,
    transform: str,
    *,
    body_mass: bool = False,
    config: DetectorConfig | None = None,
) -> Finding | None:
    """Error (never ignored): the converted GRF does not survive being stored as float32.

    ``transform``: what made the values (``grf.right.scale = 1e-50, unit N``), for the
    message; ``body_mass``: a subject's body mass is part of it (``%BW``). A GRF
    that overflows (or is not finite) would be stored as inf; one whose heel-strike release
    level (:attr:`DetectorConfig.hs_release_fraction` of its largest |value|) is below the
    smallest normal float32 becomes 0 or denormal, so the stored trial has no loaded phase;
    one far from 0 compared with its range loses its shape to float32 rounding.
    """
    cfg = config or DetectorConfig()
    fix = (
        f"check {key}.scale, {key}.unit and the subject's weight_kg"
        if body_mass
        else f"check {key}.scale and {key}.unit"
    )
    bad = np.flatnonzero(~np.isfinite(values) | (np.abs(values) > FLOAT32_MAX))
    if len(bad):
        return Finding(
            "grf_float32",
            True,
            int(bad[0]),
            f"the GRF is {float(values[bad[0]]):.4g} after {transform}, beyond the float32 "
            f"range (±{FLOAT32_MAX:.2g}) samples are stored in: {fix}",
        )
    largest = float(np.max(np.abs(values))) if len(values) else 0.0
    if largest * cfg.hs_release_fraction < FLOAT32_TINY:
        return Finding(
            "grf_float32",
            True,
            None,
            f"the GRF becomes 0 after {transform}: its largest |value| is {largest:.3g}, and "
            f"samples are stored as float32, which is 0 or denormal below {FLOAT32_TINY:.3g}: "
            f"{fix}",
        )
    low, high = float(np.min(values)), float(np.max(values))
    error = float(np.max(np.abs(values.astype(np.float32).astype(np.float64) - values)))
    if error > FLOAT32_SHAPE_TOLERANCE * (high - low):
        return Finding(
            "grf_float32",
            True,
            None,
            f"the GRF loses its shape when stored as float32 after {transform}: its range "
            f"({low:.7g} to {high:.7g}) is small against its distance from 0, and float32 "
            f"rounds it by up to {error:.3g}: check {key}.offset (its zero)",
        )
    return None


def _unloaded(values: FloatArray, key: str, shown: str, cfg: DetectorConfig) -> Finding | None:
    """Warning: the GRF never goes from unloaded to loaded as the heel-strike detector sees it."""
    reference = float(np.percentile(values, cfg.hs_reference_percentile))
    on, off = cfg.hs_threshold_fraction * reference, cfg.hs_release_fraction * reference
    if reference <= 0 or not len(rising_edges(hysteresis_state(values, on, off))):
        return Finding(
            "grf_unloaded",
            False,
            None,
            f"the GRF has no loaded phase: it never falls below {off:.4g}{shown} and then rises "
            f"above {on:.4g}{shown} ({cfg.hs_release_fraction:.1%} and "
            f"{cfg.hs_threshold_fraction:.0%} of its {cfg.hs_reference_percentile:g}th "
            "percentile), so no heel strike "
            f"is found in this file (none in a trial of sitting only; otherwise correct its "
            f"zero with {key}.offset, or check {key}.column)",
        )
    return None


def rate_drift(time_s: FloatArray, linenos: Sequence[int]) -> Finding | None:
    """Warning: the sample rate of :data:`DRIFT_WINDOW_S` windows differs by > 2 %."""
    dt = np.diff(time_s)
    positive = dt[dt > 0]
    if len(positive) < 2 * DRIFT_MIN_INTERVALS:
        return None
    steady = (dt > 0) & (dt < _GAP_FACTOR * float(np.median(positive)))
    window = np.floor((time_s[:-1] - time_s[0]) / DRIFT_WINDOW_S).astype(np.int64)
    rates: list[tuple[float, int]] = []
    for w in np.unique(window[steady]).tolist():
        chosen = steady & (window == w)
        if np.count_nonzero(chosen) >= DRIFT_MIN_INTERVALS:
            first = int(np.flatnonzero(chosen)[0])
            rates.append((float(np.count_nonzero(chosen) / np.sum(dt[chosen])), first))
    if len(rates) < 2:
        return None
    values = np.array([r for r, _ in rates])
    drift = float((values.max() - values.min()) / np.median(values))
    if not drift > DRIFT_FRACTION:
        return None
    slow, fast = rates[int(np.argmin(values))], rates[int(np.argmax(values))]
    return Finding(
        "rate_drift",
        False,
        None,
        f"the sample rate drifts by {drift:.1%}: {fast[0]:.5g} Hz in the {DRIFT_WINDOW_S:g} s "
        f"from line {linenos[fast[1]]}, {slow[0]:.5g} Hz in those from line {linenos[slow[1]]}; "
        "the time stamps are taken as the true sampling times (if the logger wrote nominal "
        "times instead, they are wrong)",
    )


@dataclass(frozen=True, slots=True)
class NanRun:
    """Samples ``start`` to ``stop`` (exclusive) without a value; ``span_s`` is bridged."""

    start: int
    stop: int
    span_s: float


def nan_runs(values: FloatArray, time_s: FloatArray) -> list[NanRun]:
    """The runs of NaN samples and the time each bridges (from the neighbouring values)."""
    missing = np.isnan(values)
    if not missing.any():
        return []
    edges = np.diff(np.concatenate(([0], missing.astype(np.int8), [0])))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    n = len(values)
    runs = []
    for start, stop in zip(starts.tolist(), stops.tolist(), strict=True):
        before = time_s[start - 1] if start > 0 else time_s[0]
        after = time_s[stop] if stop < n else time_s[n - 1]
        span = math.inf if start == 0 and stop == n else float(after - before)
        runs.append(NanRun(start, stop, span))
    return runs


def bridge_nan(values: FloatArray, time_s: FloatArray) -> FloatArray:
    """NaN samples linearly interpolated in time between their neighbours (edges held)."""
    missing = np.isnan(values)
    if not missing.any() or missing.all():
        return values
    out = values.copy()
    out[missing] = np.interp(time_s[missing], time_s[~missing], values[~missing])
    return out
