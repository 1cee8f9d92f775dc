"""Normative reference curves shipped as package data (``exotune/core/data``).

Each curve is a small CSV whose first line is a ``# source:`` provenance comment,
followed by a header row and numeric rows. ``data/README.md`` lists the citations.
The files are read with :mod:`importlib.resources`, so they load from an installed
wheel as well as from a source checkout.

Available curves (see ``available_curves``):

``bovi2011_thigh``
    Thigh angle (global, + flexion) mean and SD in deg per 1 % of the gait cycle
    (101 points, 0 % = foot strike), Bovi 2011 young group, tasks ``walk`` (natural
    speed), ``walk_xs`` … ``walk_l`` (other speeds), ``stair_ascent``, ``stair_descent``.
``bovi2011_vertical_grf``
    Vertical GRF in body weights, same layout (columns ``<task>_mean_bw``, ``<task>_sd_bw``).
``reznick2021_stair_thigh``
    Subject-mean thigh angle in deg, 150 samples per stride, circularly shifted so that
    sample 0 = MHF; ascent at 20-35° stair inclines (``thigh_i20_deg`` …) and descent
    (``thigh_d20_deg`` …).
``reznick2021_sit_stand_hip``
    Hip angle mean and SD in deg over 0-100 % of sit-to-stand and stand-to-sit
    (101 points, digitized from a figure, ±0.5°, no durations).
"""

from __future__ import annotations

import functools
from importlib import resources
from importlib.resources.abc import Traversable

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

_DATA_PACKAGE = "exotune.core"
_DATA_DIR = "data"
_SOURCE_PREFIX = "# source:"


def _data_dir() -> Traversable:
    return resources.files(_DATA_PACKAGE).joinpath(_DATA_DIR)


def available_curves() -> tuple[str, ...]:
    """Return the names of the shipped reference curves, sorted.

    Returns
    -------
    tuple of str
        File stems of the CSV files in ``exotune/core/data`` (``"bovi2011_thigh"``, …).
    """
    names = (p.name[: -len(".csv")] for p in _data_dir().iterdir() if p.name.endswith(".csv"))
    return tuple(sorted(names))


@functools.cache
def _read(name: str) -> tuple[str, tuple[str, ...], FloatArray]:
    if name not in available_curves():
        raise KeyError(f"unknown reference curve {name!r}; available: {list(available_curves())}")
    text = _data_dir().joinpath(f"{name}.csv").read_text(encoding="utf-8")
    lines = [line for line in text.splitlines() if line.strip()]
    if not lines or not lines[0].startswith(_SOURCE_PREFIX):
        raise ValueError(f"reference curve {name!r} lacks its leading '# source:' line")
    source = lines[0][len(_SOURCE_PREFIX) :].strip()
    body = [line for line in lines[1:] if not line.startswith("#")]
    header = tuple(col.strip() for col in body[0].split(","))
    table = np.array([[float(v) for v in line.split(",")] for line in body[1:]], dtype=np.float64)
    if table.ndim != 2 or table.shape[1] != len(header):
        raise ValueError(f"reference curve {name!r} has rows that do not match its header")
    table.setflags(write=False)
    return source, header, table


def load_curve(name: str) -> dict[str, FloatArray]:
    """Load one reference curve as ``{column name: values}``.

    Parameters
    ----------
    name
        One of ``available_curves()``.

    Returns
    -------
    dict of str to ndarray
        One read-only float64 array per CSV column, in file order; the first column is
        the abscissa (``pct_gait_cycle``, ``pct_from_mhf`` or ``pct_movement``).

    Raises
    ------
    KeyError
        If ``name`` is not a shipped curve.
    """
    _, header, table = _read(name)
    return {col: table[:, i] for i, col in enumerate(header)}


def curve_source(name: str) -> str:
    """Return the provenance text of a curve (its ``# source:`` line without the prefix)."""
    return _read(name)[0]
