"""SYNTHETIC recordings in the (assumed) ExoMove layout, made from exotune.core.sim.

Not real ExoMove files: the real record's layout is unknown here (docs/import.md). These
files follow the ``exomove`` preset's assumed columns so the importer can be tested end
to end; the right leg is the simulated trial, the left leg a second simulated trial.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np

from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.types import UNLABELLED, Mode, Transition

HEADER = "time,hip_flexion_right,hip_flexion_left,grf_right,grf_left,label"


@cache
def sim_trials(n_trials: int = 2, seed: int = 3) -> tuple[Trial, ...]:
    """Simulated eWalk trials of one typical subject (SIM-001), 100 Hz."""
    cohort = simulate_cohort(1, seed=seed, exo_model="ewalk", profile="typical", n_trials=n_trials)
    return tuple(s.trial for s in cohort[0][1])


def markers(mode: np.ndarray) -> list[str]:
    """The paper's transition marker on each sample where the mode changes, else ''."""
    out = [""] * len(mode)
    for k in range(1, len(mode)):
        a, b = int(mode[k - 1]), int(mode[k])
        if a != b and UNLABELLED not in (a, b):
            transition = Transition.between(Mode.from_code(a), Mode.from_code(b))
            assert transition is not None
            out[k] = transition.value
    return out


def exomove_csv(right: Trial, left: Trial, *, n: int | None = None, delimiter: str = ",") -> str:
    """A file in the assumed ExoMove layout (first ``n`` samples)."""
    n = min(len(right), len(left)) if n is None else n
    assert right.mode is not None
    labels = markers(right.mode[:n])
    rows = [HEADER.replace(",", delimiter)]
    for k in range(n):
        values = (
            f"{right.time_s[k]:.4f}",
            repr(float(right.thigh_angle_deg[k])),
            repr(float(left.thigh_angle_deg[k])),
            repr(float(right.grf[k])),
            repr(float(left.grf[k])),
            labels[k],
        )
        rows.append(delimiter.join(values))
    return "\n".join(rows) + "\n"


def write_exomove_folder(root: Path, *, subject: str = "S01", n_files: int = 2) -> list[Path]:
    """Write ``eWalk/<subject>/trial_<k>.csv`` files (SYNTHETIC) under ``root``."""
    trials = sim_trials(max(n_files, 2))
    folder = root / "eWalk" / subject
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(n_files):
        path = folder / f"trial_{k + 1}.csv"
        path.write_text(exomove_csv(trials[k], trials[(k + 1) % len(trials)], n=1500))
        paths.append(path)
    return paths
