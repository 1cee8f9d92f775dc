"""Human-exoskeleton misalignment mapping (paper eqs. 1-4, ARCHITECTURE 2.6).

The measured joint angle ``x`` is mapped to a corrected angle

    t = φ(x) · w,   φ = [1, x, ẋ, ẍ, x·ẋ, x·ẍ, ẋ·ẍ],

with ``w`` fitted by least squares to reference (literature) cycles. Units are
fixed and not normalized, as in the paper: x in deg, ẋ in deg/s, ẍ in deg/s². The
paper's Table II weights (``PAPER_TABLE_II``) only make sense in those units.

The package separates :mod:`.basis` (weights, basis, derivatives, applying the
mapping) from :mod:`.fit` (least squares and its metrics) and :mod:`.normative`
(the reference cycles). Import from ``exotune.core.mapping``.
"""

from __future__ import annotations

from .basis import (
    BASIS_TERMS,
    IDENTITY,
    N_WEIGHTS,
    PAPER_TABLE_II,
    FloatArray,
    MappingError,
    MappingWeights,
    apply_mapping,
    basis,
    derivatives,
    time_normalize,
)
from .fit import MappingFit, fit_mapping
from .normative import Source, Task, reference_cycle

__all__ = [
    "BASIS_TERMS",
    "IDENTITY",
    "N_WEIGHTS",
    "PAPER_TABLE_II",
    "FloatArray",
    "MappingError",
    "MappingFit",
    "MappingWeights",
    "Source",
    "Task",
    "apply_mapping",
    "basis",
    "derivatives",
    "fit_mapping",
    "reference_cycle",
    "time_normalize",
]
