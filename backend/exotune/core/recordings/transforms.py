"""A mapping's channel transforms: a file's time, angle and GRF columns in exotune's units.

Each channel of a mapping says how its column becomes what an exotune trial holds
(``docs/import.md``, "Channel transforms"):

- time: ``unit`` (s, ms, us, ns) and ``origin`` (``first``: the first stamp is 0 s, so that
  absolute epoch stamps such as 1.7e9 s become a trial from 0 s; ``file``: as written);
- thigh angle: ``unit`` (deg, rad), ``sign`` and ``offset_deg``: degrees, flexion positive;
- GRF: ``sign``, ``scale``, ``offset`` and ``unit`` (N, kgf, %BW of the subject's body
  mass, or raw sensor units kept as they are).

The functions here are pure and each has its inverse (``*_raw``), so that a transform
provably loses nothing (tests/unit/test_recordings_transforms.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation

import numpy as np

from ..trial import FloatArray
from ..trialio import LEGS

TIME_UNITS: dict[str, float] = {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9}
#: ``first``: times from the first stamp (the trial starts at 0 s); ``file``: as written.
TIME_ORIGINS: tuple[str, ...] = ("first", "file")
ANGLE_UNITS: tuple[str, ...] = ("deg", "rad")
#: Standard gravity (m/s²): kgf and % body weight to newtons.
STANDARD_GRAVITY = 9.80665
#: GRF units: the factor to newtons (``%BW`` per kg of body mass); ``raw`` is kept as it is.
GRF_UNITS: dict[str, float | None] = {
    "N": 1.0,
    "kgf": STANDARD_GRAVITY,
    "%BW": STANDARD_GRAVITY / 100.0,
    "raw": None,
}
#: The side of a recording whose leg is not known (``angle.unknown``, ``leg = "unknown"``).
UNKNOWN_LEG = "unknown"
#: The legs a mapping may name: left, right, or a side not known.
MAPPING_LEGS: tuple[str, ...] = (*LEGS, UNKNOWN_LEG)
#: The leg an unknown side is imported as: the method relies on right-leg measurements
#: (paper section V-D); the trial's metadata ``leg_as_recorded`` says it was not known.
METHOD_LEG = "right"
#: Stamps whose float64 spacing (one unit in the last place) is coarser than this are taken
#: relative to the first stamp from their decimal text, exactly (epoch stamps in us or ns).
EXACT_TIME_RESOLUTION_S = 1e-9

_EXACT_FACTORS = {
    "s": Decimal(1),
    "ms": Decimal("1e-3"),
    "us": Decimal("1e-6"),
    "ns": Decimal("1e-9"),
}

Column = str | int  # a header name, or a 1-based field position in files without header


@dataclass(frozen=True, slots=True)
class AngleColumn:
    """Where one leg's thigh angle is, and how to turn it into degrees, flexion positive."""

    column: Column
    unit: str = "deg"
    sign: float = 1.0
    offset_deg: float = 0.0


@dataclass(frozen=True, slots=True)
class LoadColumn:
    """Where one leg's GRF is and how to read it: ``sign × scale × (value + offset)`` in
    ``unit``, then newtons (``raw``: kept in the sensor's units).

    With ``loaded_values`` the column is a loaded flag (GRF 0/1) and the rest does not apply.
    """

    column: Column
    loaded_values: tuple[str, ...] | None = None
    sign: float = 1.0
    scale: float = 1.0
    offset: float = 0.0
    unit: str = "raw"

    @property
    def is_identity(self) -> bool:
        """True when the column's values are stored as they are."""
        return self.sign == 1 and self.scale == 1 and self.offset == 0 and self.unit in ("raw", "N")


def angle_deg(raw: FloatArray, spec: AngleColumn) -> FloatArray:
    """The thigh angle in degrees, flexion positive: ``sign × to_deg(raw) + offset_deg``."""
    degrees = np.degrees(raw) if spec.unit == "rad" else raw
    return spec.sign * degrees + spec.offset_deg


def angle_raw(angle: FloatArray, spec: AngleColumn) -> FloatArray:
    """The inverse of :func:`angle_deg`: the column's values that give ``angle`` degrees."""
    degrees = (angle - spec.offset_deg) * spec.sign  # sign is ±1: its own inverse
    return np.radians(degrees) if spec.unit == "rad" else degrees


def grf_factor(spec: LoadColumn, body_mass_kg: float | None) -> float:
    """The factor from the column's unit to the stored GRF's (1 for raw and N).

    Raises
    ------
    ValueError
        ``%BW`` without a body mass.
    """
    factor = GRF_UNITS[spec.unit]
    if factor is None:
        return 1.0
    if spec.unit == "%BW":
        if body_mass_kg is None:
            raise ValueError("%BW needs the subject's body mass")
        return factor * body_mass_kg
    return factor


def grf_value(raw: FloatArray, spec: LoadColumn, body_mass_kg: float | None = None) -> FloatArray:
    """The stored GRF: ``sign × scale × (raw + offset)`` in the column's unit, then newtons.

    ``raw`` stays in the sensor's units: offline, heel strikes are found relative to the
    trial's own 95th percentile, so only the GRF's shape, sign and zero matter
    (``DetectorConfig.hs_reference_percentile``).
    """
    return spec.sign * spec.scale * grf_factor(spec, body_mass_kg) * (raw + spec.offset)


def grf_raw(grf: FloatArray, spec: LoadColumn, body_mass_kg: float | None = None) -> FloatArray:
    """The inverse of :func:`grf_value`: the column's values that give ``grf``."""
    return grf * spec.sign / (spec.scale * grf_factor(spec, body_mass_kg)) - spec.offset


def needs_exact_time(raw: FloatArray, unit: str) -> bool:
    """True when float64 cannot hold the stamps to :data:`EXACT_TIME_RESOLUTION_S`."""
    largest = float(np.max(np.abs(raw))) if len(raw) else 0.0
    return float(np.spacing(largest)) * TIME_UNITS[unit] > EXACT_TIME_RESOLUTION_S


def time_seconds(
    raw: FloatArray, texts: Sequence[str], *, unit: str, origin: str, decimal: str = "."
) -> FloatArray:
    """Sample times in seconds: from the first stamp (``origin = "first"``) or as written.

    Large stamps (epoch seconds with microseconds, epoch microseconds or nanoseconds) are
    made relative from their decimal text, before any rounding to float64: each relative
    time is then as exact as float64 allows, not rounded at the size of the epoch.
    """
    factor = TIME_UNITS[unit]
    if origin == "file":
        return raw * factor
    if not needs_exact_time(raw, unit):
        return (raw - float(raw[0])) * factor
    try:
        stamps = [Decimal(t.replace(",", ".") if decimal == "," else t) for t in texts]
    except InvalidOperation:  # not reached: the texts were read as numbers
        return (raw - float(raw[0])) * factor
    first, exact = stamps[0], _EXACT_FACTORS[unit]
    return np.array([float((s - first) * exact) for s in stamps], dtype=np.float64)


def time_raw(time_s: FloatArray, *, unit: str, first_stamp: float = 0.0) -> FloatArray:
    """The inverse of :func:`time_seconds`: stamps in ``unit`` from ``first_stamp``."""
    return time_s / TIME_UNITS[unit] + first_stamp
