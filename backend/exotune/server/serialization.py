"""Numbers cross into JSON here: numpy scalars and arrays become Python, nan/inf become null."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np


def finite_list(values: Any) -> list[float | None]:
    """A float array as a JSON list; non-finite values become ``None``."""
    array = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(array)
    out: list[float | None] = array.tolist()
    if not finite.all():
        for index in np.flatnonzero(~finite):
            out[int(index)] = None
    return out


def jsonable(value: Any) -> Any:
    """``value`` with numpy types turned into Python ones and nan/inf into ``None``."""
    if isinstance(value, Mapping):
        return {str(key): jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(item) for item in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
