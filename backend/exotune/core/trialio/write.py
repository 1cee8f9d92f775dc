"""Write a trial file: the text (``format_trial``) and the atomic replace (``write_trial``)."""

from __future__ import annotations

import contextlib
import os
import secrets

import numpy as np

from ..trial import Trial
from .samples import check_metadata_item, float_columns, mode_code_columns
from .schema import _MODE_NAMES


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
        check_metadata_item(key, value)
        out.append(f"# {key}: {value}".rstrip())
    names: list[str] = []
    cells: list[list[str]] = []
    for column, floats in float_columns(trial):
        names.append(column)
        cells.append([repr(x) for x in floats.tolist()])
    mode_names = np.array([*_MODE_NAMES, ""])  # code -1 indexes the blank
    for column, ints in mode_code_columns(trial):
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
