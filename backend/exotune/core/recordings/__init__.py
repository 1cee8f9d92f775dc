"""Import recorded trials from other tools' CSV/TSV files with a column mapping.

A :class:`ColumnMapping` (TOML or JSON, or a shipped preset such as ``exomove``) says
which column is time, thigh angle, GRF and ground truth, and in which unit;
:func:`read_recording` turns one file into a :class:`~exotune.core.trial.Trial` and
collects every problem of the file; :func:`scan_folder` does it for a folder.
Documented for users in ``docs/import.md``.
"""

from __future__ import annotations

from .checks import CHECKS, Finding
from .mapping import (
    AngleColumn,
    ColumnMapping,
    LabelSpec,
    LoadColumn,
    MappingError,
    load_mapping,
    load_preset,
    parse_mapping_text,
    preset_names,
)
from .read import decode, read_recording
from .results import MAX_PROBLEMS_PER_FILE, FileResult, Problem, label_count
from .scan import ImportReport, find_files, scan_folder
from .timing import Timing, analyse_time, resample_hold, resample_linear, uniform_grid
from .transforms import (
    GRF_UNITS,
    MAPPING_LEGS,
    METHOD_LEG,
    TIME_ORIGINS,
    TIME_UNITS,
    UNKNOWN_LEG,
    angle_deg,
    angle_raw,
    grf_raw,
    grf_value,
    time_raw,
    time_seconds,
)

__all__ = [
    "CHECKS",
    "GRF_UNITS",
    "MAPPING_LEGS",
    "MAX_PROBLEMS_PER_FILE",
    "METHOD_LEG",
    "TIME_ORIGINS",
    "TIME_UNITS",
    "UNKNOWN_LEG",
    "AngleColumn",
    "ColumnMapping",
    "FileResult",
    "Finding",
    "ImportReport",
    "LabelSpec",
    "LoadColumn",
    "MappingError",
    "Problem",
    "Timing",
    "analyse_time",
    "angle_deg",
    "angle_raw",
    "decode",
    "find_files",
    "grf_raw",
    "grf_value",
    "label_count",
    "load_mapping",
    "load_preset",
    "parse_mapping_text",
    "preset_names",
    "read_recording",
    "resample_hold",
    "resample_linear",
    "scan_folder",
    "time_raw",
    "time_seconds",
    "uniform_grid",
]
