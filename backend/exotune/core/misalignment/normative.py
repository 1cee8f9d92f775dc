"""Normative reference cycles to fit against, from the curves shipped as package data."""

from __future__ import annotations

from typing import Literal

import numpy as np

from ..reference import load_curve
from .basis import FloatArray

Task = Literal["walk", "stair_ascent", "stair_descent"]
Source = Literal["bovi2011", "reznick2021"]

_REZNICK_INCLINES_DEG = (20, 25, 30, 35)


def reference_cycle(
    task: Task = "stair_ascent", source: Source = "bovi2011", *, incline_deg: int = 35
) -> FloatArray:
    """Return a normative mean thigh-angle cycle (deg) from the shipped package data.

    Parameters
    ----------
    task
        ``"stair_ascent"`` (default: the paper fits on W-SA cycles), ``"walk"`` or
        ``"stair_descent"``.
    source
        ``"bovi2011"``: young group, 101 points, 0 % = foot strike, so it pairs with cycles
        cut heel strike to heel strike. ``"reznick2021"``: stairs only, subject mean at
        ``incline_deg``, aligned so that sample 0 = MHF; the 150 stored samples cover
        0-99.33 % and the cycle is closed here by repeating sample 0 at 100 %, giving 151
        points that pair with cycles cut MHF to MHF.
    incline_deg
        Stair incline of the Reznick curve: 20, 25, 30 or 35 (ignored for Bovi).

    Returns
    -------
    ndarray
        The mean curve, read-only.

    Notes
    -----
    The default is Bovi stair ascent rather than Reznick, which the paper cites: the
    Reznick curves are MHF-aligned while cycles are usually cut at heel strikes, and
    Bovi's ascent MHF (60.15°) is close to the paper's reference value (60.55°), whereas
    Reznick's 20-35° stairs peak at 40-48°.
    """
    tasks = ("walk", "stair_ascent", "stair_descent")
    if task not in tasks:
        raise ValueError(f"unknown task {task!r}; use one of {list(tasks)}")
    if source == "bovi2011":
        curve = load_curve("bovi2011_thigh")[f"{task}_mean_deg"]
    elif source == "reznick2021":
        if task == "walk":
            raise ValueError("the Reznick 2021 reference data shipped here has stair curves only")
        if incline_deg not in _REZNICK_INCLINES_DEG:
            raise ValueError(f"incline_deg must be one of {_REZNICK_INCLINES_DEG}")
        key = f"thigh_{'i' if task == 'stair_ascent' else 'd'}{incline_deg}_deg"
        stored = load_curve("reznick2021_stair_thigh")[key]
        curve = np.append(stored, stored[0])
    else:
        raise ValueError(f"unknown reference source {source!r}; use 'bovi2011' or 'reznick2021'")
    out = np.array(curve, dtype=np.float64)
    out.setflags(write=False)
    return out
