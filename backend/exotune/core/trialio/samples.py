"""A trial's columns on either side of a file, shared by every trial format.

The CSV reader and writer (:mod:`.read`, :mod:`.write`) and the Parquet ones
(``exotune.interchange.parquet``) differ in how they find the columns; what a trial
must hold, and how the checked columns become a :class:`~exotune.core.trial.Trial`,
is written once, here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import numpy.typing as npt

from ..trial import FloatArray, ModeArray, Trial
from ..types import UNLABELLED
from .schema import _KEY_RE, _MODE_NAMES
from .validate import _check_time, _check_values, _Problem, declared_tolerance

#: The numeric columns, in the order the writers put them.
FLOAT_COLUMNS: tuple[str, ...] = ("time_s", "thigh_angle_deg", "grf", "thigh_velocity_deg_s")
#: The mode columns, in the order the writers put them (after the numeric ones).
MODE_CODE_COLUMNS: tuple[str, ...] = ("mode", "fsm_mode")


def check_tolerance_argument(sample_rate_tolerance: float) -> None:
    """Refuse a ``sample_rate_tolerance`` argument that is negative or not finite (ValueError)."""
    if not (math.isfinite(sample_rate_tolerance) and sample_rate_tolerance >= 0):
        raise ValueError(f"sample_rate_tolerance must be >= 0, got {sample_rate_tolerance}")


def samples_problem(
    floats: Mapping[str, FloatArray],
    texts: Mapping[str, Sequence[str]],
    linenos: list[int],
    metadata: Mapping[str, str],
    sample_rate_tolerance: float,
) -> _Problem | None:
    """The first problem of converted columns: non-finite values or the angle range, then time.

    ``texts`` are the values as the file shows them (quoted in messages), ``linenos`` the
    line (CSV) or row (Parquet) of each sample; the tolerance is the wider of the caller's
    and the one ``metadata`` declares.
    """
    problem = _check_values(floats, texts)
    if problem is None:
        tolerance = declared_tolerance(sample_rate_tolerance, metadata)
        problem = _check_time(floats["time_s"], texts["time_s"], linenos, tolerance)
    return problem


def build_trial(
    floats: Mapping[str, FloatArray],
    modes: Mapping[str, ModeArray],
    metadata: dict[str, str],
    name: str,
) -> Trial:
    """The trial of checked columns (the optional ones where the file has them)."""
    return Trial(
        time_s=floats["time_s"],
        thigh_angle_deg=floats["thigh_angle_deg"],
        grf=floats["grf"],
        mode=modes.get("mode"),
        thigh_velocity_deg_s=floats.get("thigh_velocity_deg_s"),
        fsm_mode=modes.get("fsm_mode"),
        metadata=metadata,
        name=name,
    )


def check_metadata_item(key: str, value: str) -> None:
    """Refuse what a reader would: a key that is not a word, a value not one line (ValueError)."""
    if not _KEY_RE.fullmatch(key):
        raise ValueError(f"metadata key {key!r} must be a word (letters, digits, _ . -)")
    if any(c in value for c in "\r\n\x00"):
        raise ValueError(f"metadata value of {key!r} must be one line, got {value!r}")


def float_columns(trial: Trial) -> list[tuple[str, FloatArray]]:
    """The numeric columns the trial has, as float64; ValueError at a non-finite value."""
    out: list[tuple[str, FloatArray]] = []
    for column in FLOAT_COLUMNS:
        values = getattr(trial, column)
        if values is None:
            continue
        floats = np.asarray(values, dtype=np.float64)
        if not np.all(np.isfinite(floats)):
            bad = int(np.flatnonzero(~np.isfinite(floats))[0])
            raise ValueError(f"{column}[{bad}] is {floats[bad]}; trial files hold finite numbers")
        out.append((column, floats))
    return out


def mode_code_columns(trial: Trial) -> list[tuple[str, npt.NDArray[np.int64]]]:
    """The mode columns the trial has, as codes (-1: unlabelled); ValueError at an unknown one."""
    out: list[tuple[str, npt.NDArray[np.int64]]] = []
    for column in MODE_CODE_COLUMNS:
        codes = getattr(trial, column)
        if codes is None:
            continue
        ints = np.asarray(codes, dtype=np.int64)
        bad_codes = np.flatnonzero((ints < UNLABELLED) | (ints >= len(_MODE_NAMES)))
        if len(bad_codes):
            raise ValueError(f"{column}[{bad_codes[0]}] = {ints[bad_codes[0]]} is not a mode code")
        out.append((column, ints))
    return out
