"""What a trial file may contain: column names, metadata keys, value limits.

See ``docs/trial-format.md``; the reader (:mod:`.read`, :mod:`.validate`) and the
writer (:mod:`.write`) share these definitions.
"""

from __future__ import annotations

import re

from ..types import MODES, UNLABELLED

REQUIRED_COLUMNS: tuple[str, ...] = ("time_s", "thigh_angle_deg", "grf")
OPTIONAL_COLUMNS: tuple[str, ...] = ("mode", "thigh_velocity_deg_s", "fsm_mode")
COLUMNS: tuple[str, ...] = REQUIRED_COLUMNS + OPTIONAL_COLUMNS
MODE_COLUMNS: frozenset[str] = frozenset({"mode", "fsm_mode"})
METADATA_KEYS: tuple[str, ...] = (
    "subject",
    "exo_model",
    "sample_rate_hz",
    "leg",
    "source",
    "sample_rate_tolerance",
)
#: The default of ``sample_rate_tolerance``: intervals within 5 % of the median interval.
SAMPLE_RATE_TOLERANCE = 0.05
#: Widest ``sample_rate_tolerance`` a file may declare: beyond it samples were lost or doubled.
MAX_SAMPLE_RATE_TOLERANCE = 0.9
LEGS: tuple[str, ...] = ("left", "right")
THIGH_ANGLE_RANGE_DEG: tuple[float, float] = (-90.0, 180.0)
#: Largest relative disagreement between ``sample_rate_hz`` and the measured rate.
SAMPLE_RATE_AGREEMENT = 0.01
MIN_SAMPLES = 2
#: Time stamps rounded to at most this fraction of the interval earn a rounding allowance.
ROUNDING_MAX_FRACTION = 0.25

_MODE_NAMES = tuple(m.value for m in MODES)
_MODE_CODE_OF_NAME: dict[str, int] = {m.value: m.code for m in MODES} | {"": UNLABELLED}
_KEY_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*")
_NUMBER_RE = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
