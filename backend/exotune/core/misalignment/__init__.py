"""Human-exoskeleton misalignment mapping (paper eqs. 1-4, ARCHITECTURE 2.6).

The measured joint angle ``x`` is mapped to a corrected angle

    t = φ(x) · w,   φ = [1, x, ẋ, ẍ, x·ẋ, x·ẍ, ẋ·ẍ],

with ``w`` fitted by least squares to reference (literature) cycles. Units are
fixed and not normalized, as in the paper: x in deg, ẋ in deg/s, ẍ in deg/s². The
paper's Table II weights (``PAPER_TABLE_II``) only make sense in those units.

The package separates :mod:`.basis` (weights, basis, derivatives, applying the
mapping) from :mod:`.fit` (least squares and its metrics) and :mod:`.normative`
(the reference cycles). Import from ``exotune.core.misalignment``.
"""

from __future__ import annotations

from .basis import (
    BASIS_TERMS,
    IDENTITY,
    N_WEIGHTS,
    PAPER_TABLE_II,
    FloatArray,
    MisalignmentError,
    MisalignmentWeights,
    apply_misalignment,
    basis,
    derivatives,
    time_normalize,
)
from .fit import MisalignmentFit, fit_misalignment
from .normative import Source, Task, reference_cycle

__all__ = [
    "BASIS_TERMS",
    "IDENTITY",
    "N_WEIGHTS",
    "PAPER_TABLE_II",
    "FloatArray",
    "MisalignmentError",
    "MisalignmentFit",
    "MisalignmentWeights",
    "Source",
    "Task",
    "apply_misalignment",
    "basis",
    "derivatives",
    "fit_misalignment",
    "reference_cycle",
    "time_normalize",
]
