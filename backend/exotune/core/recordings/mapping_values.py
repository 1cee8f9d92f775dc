"""A mapping's mistakes and the checks of its single values, each naming the key."""

from __future__ import annotations

import math
from typing import Any

from ..types import MODES, Mode
from .transforms import Column


class MappingError(ValueError):
    """A column mapping is not valid; the message names the key."""

    def __init__(self, key: str, message: str) -> None:
        self.key = key
        self.message = message
        super().__init__(f"mapping key {key!r}: {message}" if key else message)


def column_value(value: Any, key: str, header: bool) -> Column:
    """A column key's value: a header name, or a 1-based field position (without header)."""
    if isinstance(value, int):
        if value < 1:
            raise MappingError(key, f"a field position counts from 1, got {value}")
        return value
    if not value.strip():
        raise MappingError(key, "the column name is empty")
    if not header:
        raise MappingError(key, "format.header is false: give the field position (1, 2, …)")
    return str(value).strip()


def finite(value: Any, key: str) -> float:
    """A number key's value as a finite float."""
    try:
        number = float(value)
    except OverflowError:  # a JSON integer beyond float64
        number = math.inf
    if not math.isfinite(number):
        raise MappingError(key, f"must be a finite number, got {value!r}")
    return number


def positive(value: Any, key: str) -> float:
    """A number key's value as a positive finite float."""
    number = finite(value, key)
    if not number > 0:
        raise MappingError(key, f"must be a positive number, got {value!r}")
    return number


def texts(value: list[Any], key: str) -> tuple[str, ...]:
    """A list key's value as texts."""
    if not all(isinstance(v, str) for v in value):
        raise MappingError(key, f"must be a list of texts, got {value!r}")
    return tuple(value)


def mode_name(value: Any, key: str) -> Mode:
    """A mode key's value as a :class:`~exotune.core.types.Mode`."""
    names = [m.value for m in MODES]
    if value not in names:
        raise MappingError(key, f"must be one of {', '.join(names)}, got {value!r}")
    return Mode(value)
