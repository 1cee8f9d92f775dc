"""A mapping's channel tables validated: ``time``, ``angle.<leg>``, ``grf.<leg>``, ``leg``,
``checks`` (every key in ``docs/import.md``)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from .checks import CHECKS
from .mapping_values import MappingError, column_value, finite, positive, texts
from .timing import MAX_SAMPLE_RATE_HZ, MIN_SAMPLE_RATE_HZ, rate_bounds
from .transforms import (
    ANGLE_UNITS,
    GRF_UNITS,
    TIME_ORIGINS,
    TIME_UNITS,
    UNKNOWN_LEG,
    AngleColumn,
    Column,
    LoadColumn,
)

#: Default largest gap (dropped samples) bridged by resampling, in seconds.
DEFAULT_MAX_GAP_S = 0.1
#: Default allowed deviation of a sample interval from the mean interval, as a fraction.
DEFAULT_TOLERANCE = 0.05
#: ``grf.<leg>.scale`` converts a sensor unit to N, kgf or %BW: newtons per count of a 12- to
#: 24-bit ADC is 1e-6 to 1e3; a factor beyond these bounds is a unit mistake, not a calibration.
MIN_GRF_SCALE = 1e-9
MAX_GRF_SCALE = 1e9
#: ``grf.<leg>.offset`` is a sensor's unloaded reading: a 32-bit count is at most ~4.3e9.
MAX_GRF_OFFSET = 1e10


@dataclass(frozen=True, slots=True)
class TimeTable:
    """The validated ``time`` table."""

    column: Column | None
    unit: str
    origin: str
    sample_rate_hz: float | None
    tolerance: float
    max_gap_s: float
    resample_hz: float | None


def time_table(time: Mapping[str, Any], header: bool) -> TimeTable:
    """Validate the ``time`` table: a column or a fixed rate, its unit, tolerance and gaps."""
    column = column_value(time["column"], "time.column", header) if "column" in time else None
    unit = time.get("unit", "s")
    if unit not in TIME_UNITS:
        raise MappingError("time.unit", f"must be one of {', '.join(TIME_UNITS)}, got {unit!r}")
    origin = time.get("origin", "first")
    if origin not in TIME_ORIGINS:
        raise MappingError(
            "time.origin",
            f"must be 'first' (times from the first stamp) or 'file' (as written), got {origin!r}",
        )
    rate = (
        _rate(time["sample_rate_hz"], "time.sample_rate_hz") if "sample_rate_hz" in time else None
    )
    if column is None and rate is None:
        raise MappingError("time", "give time.column, or time.sample_rate_hz when there is none")
    if column is not None and rate is not None:
        raise MappingError(
            "time.sample_rate_hz", "give it only without time.column (the rate is then detected)"
        )
    tolerance = finite(time.get("tolerance", DEFAULT_TOLERANCE), "time.tolerance")
    if not 0 <= tolerance < 0.5:
        raise MappingError("time.tolerance", f"must be in [0, 0.5), got {tolerance!r}")
    max_gap_s = positive(time.get("max_gap_s", DEFAULT_MAX_GAP_S), "time.max_gap_s")
    resample = _rate(time["resample_hz"], "time.resample_hz") if "resample_hz" in time else None
    return TimeTable(column, unit, origin, rate, tolerance, max_gap_s, resample)


def _rate(value: Any, key: str) -> float:
    """A rate key's value: a rate gait is recorded at (:data:`.timing.MIN_SAMPLE_RATE_HZ` …)."""
    rate = positive(value, key)
    if not MIN_SAMPLE_RATE_HZ <= rate <= MAX_SAMPLE_RATE_HZ:
        raise MappingError(
            key, f"must be a rate gait is recorded at ({rate_bounds()}), got {value!r} Hz"
        )
    return rate


def angle_tables(tables: Mapping[str, Any], header: bool) -> dict[str, AngleColumn]:
    """Validate the ``angle.<leg>`` tables; at least one leg."""
    angle: dict[str, AngleColumn] = {}
    for leg, spec in tables.items():
        key = f"angle.{leg}"
        if "column" not in spec:
            raise MappingError(f"{key}.column", "missing; which column holds this leg's angle?")
        angle_unit = spec.get("unit", "deg")
        if angle_unit not in ANGLE_UNITS:
            raise MappingError(f"{key}.unit", f"must be 'deg' or 'rad', got {angle_unit!r}")
        sign = spec.get("sign", 1)
        if sign not in (1, -1):
            raise MappingError(f"{key}.sign", f"must be 1 or -1 (flexion positive), got {sign!r}")
        offset = finite(spec.get("offset_deg", 0.0), f"{key}.offset_deg")
        column = column_value(spec["column"], f"{key}.column", header)
        angle[leg] = AngleColumn(column, angle_unit, float(sign), offset)
    if not angle:
        raise MappingError("angle", "missing; give angle.left and/or angle.right")
    if UNKNOWN_LEG in angle and len(angle) > 1:
        raise MappingError(
            "angle.unknown",
            "a recording of unknown side has one leg only; drop angle.left/angle.right "
            "(or, if the sides are known, name them and drop angle.unknown)",
        )
    return angle


def load_tables(
    tables: Mapping[str, Any], header: bool, angle: Mapping[str, AngleColumn]
) -> dict[str, LoadColumn]:
    """Validate the ``grf.<leg>`` tables; one for every leg with an angle."""
    grf: dict[str, LoadColumn] = {}
    for leg, spec in tables.items():
        key = f"grf.{leg}"
        if "column" not in spec:
            raise MappingError(f"{key}.column", "missing; which column holds this leg's GRF?")
        loaded = spec.get("loaded_values")
        values = texts(loaded, f"{key}.loaded_values") if loaded is not None else None
        if values is not None and not values:
            raise MappingError(f"{key}.loaded_values", "must list at least one value")
        column = column_value(spec["column"], f"{key}.column", header)
        grf[leg] = _load_transform(spec, key, LoadColumn(column, values))
    for leg in angle:
        if leg not in grf:
            raise MappingError(f"grf.{leg}", f"missing; the mapping has angle.{leg}")
    return grf


def _load_transform(spec: Mapping[str, Any], key: str, load: LoadColumn) -> LoadColumn:
    """Validate a GRF table's ``sign``, ``scale``, ``offset`` and ``unit`` (not for a flag)."""
    sign = spec.get("sign", 1)
    if sign not in (1, -1):
        raise MappingError(
            f"{key}.sign", f"must be 1 or -1 (-1: the force is negative when loaded), got {sign!r}"
        )
    scale = finite(spec.get("scale", 1.0), f"{key}.scale")
    if not scale > 0:
        raise MappingError(
            f"{key}.scale", f"must be a positive number (flip with {key}.sign = -1), got {scale!r}"
        )
    if not MIN_GRF_SCALE <= scale <= MAX_GRF_SCALE:
        raise MappingError(
            f"{key}.scale",
            f"must be within {MIN_GRF_SCALE:g} to {MAX_GRF_SCALE:g} (one sensor unit in "
            f"{key}.unit; a factor further out is a unit mistake), got {scale!r}",
        )
    offset = finite(spec.get("offset", 0.0), f"{key}.offset")
    if not abs(offset) <= MAX_GRF_OFFSET:
        raise MappingError(
            f"{key}.offset",
            f"must be within ±{MAX_GRF_OFFSET:g} (the sensor's unloaded reading, negated, in "
            f"its own units), got {offset!r}",
        )
    unit = spec.get("unit", "raw")
    if unit not in GRF_UNITS:
        raise MappingError(f"{key}.unit", f"must be one of {', '.join(GRF_UNITS)}, got {unit!r}")
    transform = LoadColumn(load.column, None, float(sign), scale, offset, unit)
    if load.loaded_values is not None:
        if not transform.is_identity:
            raise MappingError(
                key,
                "a loaded flag (loaded_values) is 0 or 1: it takes no sign, scale, offset or unit",
            )
        return load
    return transform


def default_leg(leg: str | None, angle: Mapping[str, AngleColumn]) -> str | None:
    """Validate ``leg``: one of the legs the mapping has an angle of (or none)."""
    if leg is not None and leg not in angle:
        hint = (
            "; a recording whose side is not known names its tables angle.unknown and grf.unknown"
            if leg == UNKNOWN_LEG
            else ""
        )
        raise MappingError(
            "leg", f"must be a leg the mapping has ({', '.join(angle)}), got {leg!r}{hint}"
        )
    return leg


def ignored_checks(checks: Mapping[str, Any]) -> frozenset[str]:
    """Validate ``checks.ignore``: names of plausibility checks not to run."""
    names = texts(checks.get("ignore", []), "checks.ignore")
    for name in names:
        if name not in CHECKS:
            raise MappingError("checks.ignore", f"no check {name!r}; checks: {', '.join(CHECKS)}")
    return frozenset(names)
