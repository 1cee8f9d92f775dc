"""Write a trial file: the text (``format_trial``) and the atomic replace (``write_trial``)."""

from __future__ import annotations

import contextlib
import os
import secrets

import numpy as np

from ..trial import FloatArray, Trial
from ..types import UNLABELLED
from .schema import _KEY_RE, _MODE_NAMES


def format_trial(trial: Trial) -> str:
    """Return the text of the trial file for ``trial``.

    Metadata lines come first (in ``trial.metadata`` order), then the header
    and one row per sample. Floats are written with ``repr``, which reads back
    to the identical float64.

    Raises
    ------
    ValueError
        When the trial cannot be written as a readable file: a metadata key that
        is not a word, a metadata value with a line break, a non-finite number
        or an unknown mode code.
    """
    out: list[str] = []
    for key, value in trial.metadata.items():
        if not _KEY_RE.fullmatch(key):
            raise ValueError(f"metadata key {key!r} must be a word (letters, digits, _ . -)")
        if any(c in value for c in "\r\n\x00"):
            raise ValueError(f"metadata value of {key!r} must be one line, got {value!r}")
        out.append(f"# {key}: {value}".rstrip())

    float_columns: list[tuple[str, FloatArray | None]] = [
        ("time_s", trial.time_s),
        ("thigh_angle_deg", trial.thigh_angle_deg),
        ("grf", trial.grf),
        ("thigh_velocity_deg_s", trial.thigh_velocity_deg_s),
    ]
    names: list[str] = []
    cells: list[list[str]] = []
    for column, values in float_columns:
        if values is None:
            continue
        floats = np.asarray(values, dtype=np.float64)
        if not np.all(np.isfinite(floats)):
            bad = int(np.flatnonzero(~np.isfinite(floats))[0])
            raise ValueError(f"{column}[{bad}] is {floats[bad]}; trial files hold finite numbers")
        names.append(column)
        cells.append([repr(x) for x in floats.tolist()])
    mode_names = np.array([*_MODE_NAMES, ""])  # code -1 indexes the blank
    for column, codes in (("mode", trial.mode), ("fsm_mode", trial.fsm_mode)):
        if codes is None:
            continue
        ints = np.asarray(codes, dtype=np.int64)
        bad_codes = np.flatnonzero((ints < UNLABELLED) | (ints >= len(_MODE_NAMES)))
        if len(bad_codes):
            raise ValueError(f"{column}[{bad_codes[0]}] = {ints[bad_codes[0]]} is not a mode code")
        names.append(column)
        cells.append(mode_names[ints].tolist())
    out.append(",".join(names))
    out.extend(",".join(row) for row in zip(*cells, strict=True))
    return "\n".join(out) + "\n"


def write_trial(trial: Trial, path: str | os.PathLike[str]) -> None:
    """Write ``trial`` to ``path`` atomically (temporary file in the same folder, then rename).

    Raises
    ------
    ValueError
        See :func:`format_trial`.
    OSError
        When the folder is not writable.
    """
    target = os.fspath(path)
    text = format_trial(trial)
    folder, base = os.path.split(os.path.abspath(target))
    temporary = os.path.join(folder, f".{base}.{secrets.token_hex(6)}.tmp")
    fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        raise
