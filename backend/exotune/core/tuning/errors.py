"""The tuning error: its own module, so that the result and the proof can both raise it."""

from __future__ import annotations


class TuningError(ValueError):
    """Tuning cannot run (or cannot propose thresholds) on this input; the message says why."""
