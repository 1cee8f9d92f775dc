"""The in-memory trial: sample arrays, ground truth and metadata."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
import numpy.typing as npt

from .types import UNLABELLED, Mode, Transition

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
ModeArray = npt.NDArray[np.int8]


@dataclass(frozen=True, eq=False)
class Trial:
    """One recording of one leg.

    Attributes
    ----------
    time_s
        Sample times in seconds, strictly increasing, (nearly) uniform.
    thigh_angle_deg
        Thigh (hip flexion) angle, flexion positive.
    grf
        Ground reaction force under the instrumented foot, any unit.
    mode
        Ground truth as mode codes (``Mode.code``), ``UNLABELLED`` (-1) where
        nobody labelled; None when the trial has no ground truth at all.
    thigh_velocity_deg_s
        Thigh velocity as the device computed it, or None.
    fsm_mode
        The device's own online FSM output as mode codes, or None.
    metadata
        ``# key: value`` lines of the trial file (subject, exo_model, sample_rate_hz, leg, source).
    name
        Where the trial came from (file path or id), used in messages.
    """

    time_s: FloatArray
    thigh_angle_deg: FloatArray
    grf: FloatArray
    mode: ModeArray | None = None
    thigh_velocity_deg_s: FloatArray | None = None
    fsm_mode: ModeArray | None = None
    metadata: Mapping[str, str] = field(default_factory=dict)
    name: str = ""

    def __post_init__(self) -> None:
        n = len(self.time_s)
        for label, arr in (
            ("thigh_angle_deg", self.thigh_angle_deg),
            ("grf", self.grf),
            ("mode", self.mode),
            ("thigh_velocity_deg_s", self.thigh_velocity_deg_s),
            ("fsm_mode", self.fsm_mode),
        ):
            if arr is not None and len(arr) != n:
                raise ValueError(f"{label} has {len(arr)} samples, time_s has {n}")
        object.__setattr__(self, "metadata", MappingProxyType(dict(self.metadata)))

    def __len__(self) -> int:
        return len(self.time_s)

    @property
    def sample_rate_hz(self) -> float:
        """Sample rate from the metadata, else from the median sample interval."""
        declared = self.metadata.get("sample_rate_hz")
        if declared:
            return float(declared)
        if len(self.time_s) < 2:
            raise ValueError(f"{self.name or 'trial'}: too few samples to know the sample rate")
        return float(1.0 / np.median(np.diff(self.time_s)))

    @property
    def duration_s(self) -> float:
        """Time from the first to the last sample."""
        return float(self.time_s[-1] - self.time_s[0]) if len(self.time_s) else 0.0

    @property
    def subject(self) -> str:
        """Subject code from the metadata ('' when absent)."""
        return self.metadata.get("subject", "")

    @property
    def exo_model(self) -> str:
        """Exoskeleton model from the metadata ('' when absent)."""
        return self.metadata.get("exo_model", "")

    @property
    def is_labelled(self) -> bool:
        """True when at least one sample carries a ground-truth mode."""
        return self.mode is not None and bool(np.any(self.mode != UNLABELLED))


@dataclass(frozen=True, slots=True)
class GtTransition:
    """One ground-truth transition: the labelled mode changed at ``time_s``."""

    transition: Transition
    time_s: float
    index: int


def gt_transitions(
    mode: ModeArray, time_s: FloatArray, *, include_unknown: bool = False
) -> list[GtTransition]:
    """List the ground-truth transitions of a mode array.

    Unlabelled samples (-1) are skipped: a change ``a → (blank) → b`` is one
    transition ``a → b`` at the first sample labelled ``b``. Changes with no FSM
    edge (e.g. sit → stair ascent) are dropped unless ``include_unknown``; they
    cannot be detected by a star-topology FSM.
    """
    labelled = np.flatnonzero(mode != UNLABELLED)
    if len(labelled) < 2:
        return []
    codes = mode[labelled]
    change = np.flatnonzero(codes[1:] != codes[:-1]) + 1
    out: list[GtTransition] = []
    for k in change:
        src, dst = Mode.from_code(int(codes[k - 1])), Mode.from_code(int(codes[k]))
        transition = Transition.between(src, dst)
        if transition is None and not include_unknown:
            continue
        if transition is not None:
            idx = int(labelled[k])
            out.append(GtTransition(transition, float(time_s[idx]), idx))
    return out
