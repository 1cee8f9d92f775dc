"""ML-trained transition thresholds (paper section II-B, ARCHITECTURE 2.7).

Each transition is a binary classification problem on one ICF (``ICF_OF``): the
*positives* are the ICF values at ground-truth transition cycles of that type, the
*negatives* the ICF values at steady-state events of the source mode. A classifier
fitted on this 1-D feature has a decision boundary that is a single number, the
threshold the FSM compares against. Direction matters: for lower-bounded transitions
(W-S, W-SA, W-SD) the FSM fires when ICF > threshold, so the positives must lie
above the boundary; for upper-bounded ones (S-W, SA-W, SD-W) below.

Everything here works on arrays; extracting the ICF samples from trials happens elsewhere.

The package follows the steps: :mod:`.samples` (inputs, statistics, the error),
:mod:`.threshold` (one linear threshold), :mod:`.compare` (the six-family table),
:mod:`.population` (all transitions). Import from ``exotune.core.training``.
"""

from __future__ import annotations

from .compare import ClassifierResult, compare_classifiers
from .population import PopulationTraining, train_population
from .samples import FloatArray, IcfSamples, IcfStats, IntArray, TrainingError
from .threshold import CLASSIFIERS, Method, train_threshold

__all__ = [
    "CLASSIFIERS",
    "ClassifierResult",
    "FloatArray",
    "IcfSamples",
    "IcfStats",
    "IntArray",
    "Method",
    "PopulationTraining",
    "TrainingError",
    "compare_classifiers",
    "train_population",
    "train_threshold",
]
