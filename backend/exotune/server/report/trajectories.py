"""Thigh-angle trajectories per mode: the subject's cycles (time-normalized) and the references.

Pure functions on the core's arrays. Walk and stairs are cut heel strike to heel strike
(the detector's HS events), so they pair with Bovi 2011 (0 % = foot strike). Sitting has
no cycle: its trajectory is the stand-to-sit movement into each labelled sit segment,
compared with Reznick 2021's stand-to-sit curve.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ...core.events import EventKind, EventStream
from ...core.reference import load_curve
from ...core.trial import Trial
from ...core.types import MODE_CODES, MODES, Mode

FloatArray = npt.NDArray[np.float64]

N_POINTS = 101
#: A heel-strike-to-heel-strike cycle shorter or longer than this is not a stride.
CYCLE_S = (0.4, 3.0)
#: Stand-to-sit: the seated angle is the median of the sit segment; the movement ends when
#: the thigh first comes within SIT_END_DEG of it and starts where the rise into it starts
#: (the last sample before the end, within SIT_LOOKBACK_S, where the thigh flexes slower than
#: SIT_START_DEG_S); a movement smaller than SIT_MIN_RANGE_DEG is none.
SIT_END_DEG, SIT_START_DEG_S, SIT_LOOKBACK_S, SIT_MIN_RANGE_DEG = 5.0, 10.0, 3.0, 20.0


@dataclass(frozen=True)
class ModeTrajectory:
    """One mode: the subject's normalized cycles and the reference curve."""

    mode: Mode
    cycles_deg: FloatArray  # (n_cycles, N_POINTS)
    reference_mean_deg: FloatArray
    reference_sd_deg: FloatArray | None
    reference_name: str
    x_label: str
    reference_extra_deg: FloatArray | None = None  # the sit thigh proxy (no SD)

    @property
    def n_cycles(self) -> int:
        """How many cycles of the subject the mode has."""
        return int(self.cycles_deg.shape[0])


def normalize(values: FloatArray, n_points: int = N_POINTS) -> FloatArray:
    """Resample one cycle to ``n_points`` over 0–100 % (linear interpolation)."""
    return np.interp(
        np.linspace(0.0, 1.0, n_points), np.linspace(0.0, 1.0, len(values)), values
    ).astype(np.float64)


def _runs(mode: npt.NDArray[np.int8], code: int) -> list[tuple[int, int]]:
    """(start, stop) of each run of ``code`` in the mode array."""
    inside = np.concatenate([[False], mode == code, [False]])
    edges = np.flatnonzero(np.diff(inside.astype(np.int8)))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def gait_cycles(trial: Trial, events: EventStream, mode: Mode) -> list[FloatArray]:
    """Heel-strike-to-heel-strike cycles lying inside one run of ``mode``, none at its edges.

    The first and the last cycle of each run are left out: around a labelled transition
    they mix two modes (and the label lags the real moment).
    """
    if trial.mode is None:
        return []
    hs = events.index[events.of_kind(EventKind.HS)]
    out = []
    for start, stop in _runs(trial.mode, MODE_CODES[mode]):
        inside = hs[(hs >= start) & (hs < stop)]
        for a, b in zip(inside[1:-2], inside[2:-1], strict=True):
            duration_s = float(trial.time_s[b] - trial.time_s[a])
            if CYCLE_S[0] <= duration_s <= CYCLE_S[1]:
                out.append(normalize(trial.thigh_angle_deg[a : b + 1]))
    return out


def sit_movements(trial: Trial) -> list[FloatArray]:
    """The stand-to-sit movement into each labelled sit segment (see the module constants)."""
    if trial.mode is None:
        return []
    angle, time_s = trial.thigh_angle_deg, trial.time_s
    out = []
    for start, stop in _runs(trial.mode, MODE_CODES[Mode.SIT]):
        seated = float(np.median(angle[start:stop]))
        reached = np.flatnonzero(angle[:stop] >= seated - SIT_END_DEG)
        reached = reached[reached >= np.searchsorted(time_s, time_s[start] - SIT_LOOKBACK_S)]
        if not len(reached):
            continue
        end = int(reached[0])
        first = int(np.searchsorted(time_s, time_s[end] - SIT_LOOKBACK_S))
        if end - first < 2:  # seated from the trial's first samples: no movement into it
            continue
        speed = np.gradient(angle[first : end + 1], time_s[first : end + 1])
        slow = np.flatnonzero(speed[:-1] < SIT_START_DEG_S)
        if not len(slow):
            continue
        begin = first + int(slow[-1])
        if end - begin >= 2 and seated - float(angle[begin]) >= SIT_MIN_RANGE_DEG:
            out.append(normalize(angle[begin : end + 1]))
    return out


def _stack(cycles: Sequence[FloatArray]) -> FloatArray:
    return np.vstack(cycles) if cycles else np.empty((0, N_POINTS))


def trial_cycles(trial: Trial, events: EventStream) -> dict[Mode, list[FloatArray]]:
    """One trial's cycles per mode: gait cycles for walk and stairs, stand-to-sit for sit."""
    return {
        mode: sit_movements(trial) if mode is Mode.SIT else gait_cycles(trial, events, mode)
        for mode in MODES
    }


def trajectories(per_trial: Sequence[dict[Mode, list[FloatArray]]]) -> list[ModeTrajectory]:
    """Per mode (walk, sit, stair ascent, stair descent): the trials' cycles and the reference."""
    bovi = load_curve("bovi2011_thigh")
    reznick = load_curve("reznick2021_sit_stand_hip")
    out = []
    for mode in MODES:
        cycles = _stack([c for cut in per_trial for c in cut[mode]])
        if mode is Mode.SIT:
            out.append(
                ModeTrajectory(
                    mode,
                    cycles,
                    reznick["stand2sit_hip_mean_deg"],
                    reznick["stand2sit_hip_sd_deg"],
                    "Reznick 2021 stand-to-sit: hip angle mean ± SD; thigh proxy dashed",
                    "% of the stand-to-sit movement",
                    reference_extra_deg=reznick["stand2sit_thigh_proxy_deg"],
                )
            )
            continue
        out.append(
            ModeTrajectory(
                mode,
                cycles,
                bovi[f"{mode.value}_mean_deg"],
                bovi[f"{mode.value}_sd_deg"],
                f"Bovi 2011 {mode.value.replace('_', ' ')}: thigh angle mean ± SD",
                "% of the gait cycle (heel strike to heel strike)",
            )
        )
    return out
