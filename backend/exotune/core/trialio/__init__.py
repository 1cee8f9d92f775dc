"""Read and write exotune trial CSV files.

The format is documented for researchers in ``docs/trial-format.md``: optional
``# key: value`` metadata lines, a header naming the columns, one row per sample.
Reading validates everything a user can get wrong and reports it as a
:class:`TrialFormatError` that names the file, the line and the column.

The package splits along the file's life: :mod:`.read` (lines and fields),
:mod:`.validate` (values), :mod:`.write`, with the shared :mod:`.schema`,
:mod:`.errors` and :mod:`.samples` (the columns every trial format checks and builds a
trial from; ``exotune.interchange.parquet`` uses it too). Import from
``exotune.core.trialio``; the submodules are internal.
"""

from __future__ import annotations

from .errors import TrialFormatError

# Pickled TrialFormatErrors from before the split refer to exotune.core.trialio._restore_error.
from .errors import _restore_error as _restore_error
from .read import parse_trial, read_trial
from .schema import (
    COLUMNS,
    LEGS,
    METADATA_KEYS,
    MIN_SAMPLES,
    MODE_COLUMNS,
    OPTIONAL_COLUMNS,
    REQUIRED_COLUMNS,
    ROUNDING_MAX_FRACTION,
    SAMPLE_RATE_AGREEMENT,
    THIGH_ANGLE_RANGE_DEG,
)
from .write import format_trial, write_trial

__all__ = [
    "COLUMNS",
    "LEGS",
    "METADATA_KEYS",
    "MIN_SAMPLES",
    "MODE_COLUMNS",
    "OPTIONAL_COLUMNS",
    "REQUIRED_COLUMNS",
    "ROUNDING_MAX_FRACTION",
    "SAMPLE_RATE_AGREEMENT",
    "THIGH_ANGLE_RANGE_DEG",
    "TrialFormatError",
    "format_trial",
    "parse_trial",
    "read_trial",
    "write_trial",
]
