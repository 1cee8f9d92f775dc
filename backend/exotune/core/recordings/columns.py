"""Turn a file's columns into arrays, adding a problem for every bad cell."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..trial import FloatArray, ModeArray
from ..trialio import THIGH_ANGLE_RANGE_DEG
from ..types import UNLABELLED, Mode
from .checks import bridge_nan, nan_runs
from .mapping import AngleColumn, Column, ColumnMapping
from .results import _Collector
from .transforms import angle_deg


def spec_column(column: Column | None) -> str:
    """A column as named in problems: its header name, or 'field N'."""
    return f"field {column}" if isinstance(column, int) else str(column)


def numbers(
    values: Sequence[str],
    column: str,
    linenos: list[int],
    decimal: str,
    out: _Collector,
    *,
    allow_nan: bool = False,
) -> FloatArray | None:
    """Convert a column to floats; every empty, non-number or non-finite cell is a problem.

    ``allow_nan``: 'nan' cells are kept as NaN (a sensor's dropout, bridged or refused by
    :func:`bridge_missing`); empty, text and infinite cells are still problems.
    """
    texts = [v.replace(",", ".") for v in values] if decimal == "," else list(values)
    try:
        if "_" in "".join(texts):  # float() accepts '1_000'; a CSV should not
            raise ValueError
        numbers = np.array(texts, dtype=np.float64)
    except ValueError:
        numbers = np.full(len(texts), np.nan)
        bad = False
        for k, value in enumerate(texts):
            try:
                if not value or "_" in value:
                    raise ValueError
                numbers[k] = float(value)
            except ValueError:
                what = "empty value; expected a number" if not value else None
                out.add(linenos[k], column, what or f"value {values[k]!r} is not a number")
                bad = True
                continue
            if not (math.isfinite(numbers[k]) or (allow_nan and math.isnan(numbers[k]))):
                out.add(linenos[k], column, f"value {values[k]!r} is not a finite number")
                bad = True
        return None if bad else numbers
    refused = np.isinf(numbers) if allow_nan else ~np.isfinite(numbers)
    for k in (int(i) for i in np.flatnonzero(refused)):
        out.add(linenos[k], column, f"value {values[k]!r} is not a finite number")
    return None if refused.any() else numbers


def bridge_missing(
    values: FloatArray,
    time_s: FloatArray,
    column: str,
    linenos: list[int],
    max_gap_s: float,
    out: _Collector,
) -> FloatArray | None:
    """NaN samples bridged by linear interpolation (a warning) when no run of them spans
    more than ``max_gap_s``; a longer run is a problem (interpolating it would invent gait).
    """
    runs = nan_runs(values, time_s)
    if not runs:
        return values
    long = [r for r in runs if r.span_s > max_gap_s]
    for run in long:
        span = "every sample" if math.isinf(run.span_s) else f"{run.span_s:.3g} s"
        out.add(
            linenos[run.start],
            column,
            f"no value (NaN) on {run.stop - run.start} samples, lines {linenos[run.start]}-"
            f"{linenos[run.stop - 1]} ({span}), longer than time.max_gap_s = {max_gap_s:g} s: "
            "interpolating would invent gait; cut the file there, or raise time.max_gap_s",
        )
    if long:
        return None
    count = sum(r.stop - r.start for r in runs)
    worst = max(runs, key=lambda r: r.span_s)
    out.warn(
        linenos[runs[0].start],
        column,
        f"no value (NaN) on {count} sample(s) in {len(runs)} run(s), bridged by linear "
        f"interpolation (the longest {worst.span_s:.3g} s, lines {linenos[worst.start]}-"
        f"{linenos[worst.stop - 1]}; at most time.max_gap_s = {max_gap_s:g} s)",
    )
    return bridge_nan(values, time_s)


def to_degrees(
    raw: FloatArray, texts: Sequence[str], spec: AngleColumn, linenos: list[int], out: _Collector
) -> FloatArray | None:
    """The thigh angle in degrees (:func:`.transforms.angle_deg`); out of range: a problem."""
    angle = angle_deg(raw, spec)
    low, high = THIGH_ANGLE_RANGE_DEG
    outside = np.flatnonzero((angle < low) | (angle > high))
    column = spec_column(spec.column)
    for k in (int(i) for i in outside):
        converted = (
            ""
            if spec.unit == "deg" and spec.sign == 1 and not spec.offset_deg
            else (
                f" (from {texts[k].strip()} {spec.unit}"
                + (f", sign {spec.sign:+g}" if spec.sign != 1 else "")
                + (f", offset {spec.offset_deg:+g} deg" if spec.offset_deg else "")
                + ")"
            )
        )
        out.add(
            linenos[k],
            column,
            f"thigh angle {angle[k]:.6g} deg{converted} is outside the plausible range "
            f"[{low:g}, {high:g}] deg; check the unit, sign and offset_deg of the mapping",
        )
    return None if len(outside) else angle


def flags(
    values: Sequence[str],
    loaded: tuple[str, ...],
    column: str,
    linenos: list[int],
    out: _Collector,
) -> FloatArray | None:
    """A loaded flag column as GRF 0/1; an empty cell is a problem."""
    texts = [v.strip() for v in values]
    for k, value in enumerate(texts):
        if not value:
            out.add(
                linenos[k],
                column,
                f"empty value; expected a loaded flag ({', '.join(loaded)} = loaded)",
            )
    accepted = set(loaded)
    grf = np.array([1.0 if v in accepted else 0.0 for v in texts])
    return None if "" in texts else grf


def labels(
    values: Sequence[str], mapping: ColumnMapping, linenos: list[int], out: _Collector
) -> ModeArray | None:
    spec = mapping.labels
    assert spec is not None
    column = spec_column(spec.column)
    blank = set(spec.blank)
    texts = [v.strip() for v in values]
    codes = np.full(len(texts), UNLABELLED, dtype=np.int8)
    bad = False
    if spec.kind == "modes":
        for k, value in enumerate(texts):
            if value in blank:
                continue
            found = spec.modes.get(value)
            if found is None:
                bad = True
                out.add(
                    linenos[k],
                    column,
                    f"unknown mode label {value!r}; known: {', '.join(spec.modes)} "
                    "(add it to labels.modes, or to labels.blank)",
                )
            else:
                codes[k] = found.code
        return None if bad else codes
    current: Mode = spec.initial_mode
    since = linenos[0]
    for k, value in enumerate(texts):
        if value not in blank:
            transition = spec.markers.get(value)
            if transition is None:
                bad = True
                out.add(
                    linenos[k],
                    column,
                    f"unknown transition marker {value!r}; known: {', '.join(spec.markers)} "
                    "(add it to labels.markers, or to labels.blank)",
                )
            elif transition.source is not current:
                bad = True
                out.add(
                    linenos[k],
                    column,
                    f"marker {value!r} ({transition.value}) starts from {transition.source.value} "
                    f"but the mode is {current.value} since line {since}",
                )
            else:
                current, since = transition.target, linenos[k]
        codes[k] = current.code
    return None if bad else codes
