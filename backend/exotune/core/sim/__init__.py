"""Gait simulator: labelled synthetic trials for tests, demos and benchmarks.

Simulated data is never real data: every trial it makes says ``source: simulated``
in its metadata.

>>> from exotune.core.sim import simulate_cohort
>>> cohort = simulate_cohort(2, seed=0, exo_model="ewalk", profile="mixed", n_trials=1)
>>> [subject.profile for subject, _ in cohort]
['typical', 'outlier']
"""

from __future__ import annotations

from .gait import GaitSignal
from .protocol import (
    SimulatedTrial,
    draw_cohort,
    simulate_cohort,
    simulate_subject,
    simulate_trial,
)
from .subject import OUTLIER_KINDS, PROFILES, GaitParams, SubjectParams, draw_subject
from .truth import TrueEvents

__all__ = [
    "OUTLIER_KINDS",
    "PROFILES",
    "GaitParams",
    "GaitSignal",
    "SimulatedTrial",
    "SubjectParams",
    "TrueEvents",
    "draw_cohort",
    "draw_subject",
    "simulate_cohort",
    "simulate_subject",
    "simulate_trial",
]
