"""Labelled trials built straight from published mean curves — not from exotune's simulator.

A second, independent gait source for the tuning tests, so that what tuning proves is not
only what exotune's own simulator happens to produce. Nothing here imports
``exotune.core.sim``; the curves are the public reference data the package carries in
``exotune/core/data`` (provenance in each file's first line):

- level walking: Bovi et al. 2011, young adults, natural speed — the mean thigh angle and
  vertical GRF over the gait cycle (0 = foot strike);
- stair ascent: Reznick et al. 2021 — subject-mean thigh curves on 20°, 25° and 30° stairs
  (MHF 39.8°, 43.7°, 45.3°: all below Table I's W-SA of 50.52°, like the prosthesis user of
  issue 16), 150 samples per stride from MHF, and the GRF is Bovi's stair-ascent curve. The
  files do not say where the foot strikes: here 6 % of a stride after the MHF, where Reznick's
  curves have dropped 2–3° from their peak (on stairs the foot is placed at the end of the
  swing, just after peak hip flexion; Bovi's steep-stair thigh peaks at foot strike).

A trial walks, climbs and walks again; strides get their own duration (± 4 %), amplitude
(± 3 %) and sensor noise, and the change between tasks is blended over the first 40 % of the
new task's first stride. The observer labels each transition 0.3 s after the first foot
strike of the new task. 250 Hz, GRF in newtons (a 70 kg subject), thigh in degrees.
"""

from __future__ import annotations

import csv
from functools import cache
from pathlib import Path

import numpy as np
import numpy.typing as npt

import exotune.core
from exotune.core.trial import Trial
from exotune.core.types import Mode

REFERENCE = Path(exotune.core.__file__).parent / "data"
FloatArray = npt.NDArray[np.float64]
RATE_HZ = 250.0
BODY_WEIGHT_N = 70.0 * 9.81
REACTION_S = 0.3
#: Foot strike after the MHF on stairs, in strides (an assumption: see the module docstring).
STAIR_STRIKE_AFTER_MHF = 0.06


@cache
def _column(path: str, column: str) -> FloatArray:
    """One column of a packaged reference file (its first line is the provenance)."""
    with (REFERENCE / path).open(newline="", encoding="utf-8") as f:
        rows = csv.DictReader(line for line in f if not line.startswith("#"))
        return np.asarray([float(r[column]) for r in rows], dtype=np.float64)


def _one_cycle(curve: FloatArray) -> FloatArray:
    """Bovi's 0-100 % curves hold 101 points: 100 % is 0 % of the next cycle."""
    return curve[:-1] if len(curve) == 101 else curve


@cache
def stair_thigh(incline: int) -> FloatArray:
    """Reznick's mean thigh curve on ``incline``° stairs, rolled so that 0 = foot strike."""
    curve = _column("reznick2021_stair_thigh.csv", f"thigh_i{incline}_deg")
    strike = round(STAIR_STRIKE_AFTER_MHF * len(curve))
    return np.roll(curve, -strike)


def walk_thigh() -> FloatArray:
    """Bovi's natural-walking thigh curve over one cycle (0 = foot strike)."""
    return _one_cycle(_column("bovi2011_thigh.csv", "walk_mean_deg"))


def grf(task: str) -> FloatArray:
    """Bovi's vertical GRF (body weights) over one cycle of ``walk`` or ``stair_ascent``."""
    return _one_cycle(_column("bovi2011_vertical_grf.csv", f"{task}_mean_bw"))


def _resample(curve: FloatArray, n: int) -> FloatArray:
    """A periodic curve resampled to ``n`` points over one cycle."""
    x = np.linspace(0.0, 1.0, len(curve), endpoint=False)
    return np.interp(np.linspace(0.0, 1.0, n, endpoint=False), x, curve, period=1.0)


def _stride(task: str, incline: int, rng: np.random.Generator) -> tuple[FloatArray, FloatArray]:
    """One stride's thigh angle (deg) and GRF (N), with its own duration and amplitude."""
    period = (1.0 if task == "walk" else 1.25) * (1.0 + rng.uniform(-0.04, 0.04))
    n = round(period * RATE_HZ)
    thigh = walk_thigh() if task == "walk" else stair_thigh(incline)
    force = grf(task)
    scale = 1.0 + rng.uniform(-0.03, 0.03)
    return scale * _resample(thigh, n), BODY_WEIGHT_N * _resample(force, n)


def reference_trial(
    seed: int, *, incline: int = 25, walk: int = 6, climb: int = 8, name: str = ""
) -> Trial:
    """Walk ``walk`` strides, climb ``climb`` strides of ``incline``° stairs, walk again."""
    rng = np.random.default_rng(seed)
    plan = ["walk"] * walk + ["stair_ascent"] * climb + ["walk"] * walk
    angles: list[FloatArray] = []
    forces: list[FloatArray] = []
    labels: list[tuple[int, Mode]] = [(0, Mode.WALK)]
    start = 0
    for k, task in enumerate(plan):
        theta, force = _stride(task, incline, rng)
        if k and plan[k - 1] != task:
            # The first stride of a new task blends in from the old task's curve.
            other = "walk" if task != "walk" else "stair_ascent"
            old, _ = _stride(other, incline, rng)
            old = _resample(old, len(theta))
            w = np.clip(np.arange(len(theta)) / (0.4 * len(theta)), 0.0, 1.0)
            theta = (1 - w) * old + w * theta
            labels.append((start + round(REACTION_S * RATE_HZ), Mode(task)))
        angles.append(theta)
        forces.append(force)
        start += len(theta)
    angle = np.concatenate(angles) + rng.normal(0.0, 0.3, start)
    force = np.clip(np.concatenate(forces) + rng.normal(0.0, 5.0, start), 0.0, None)
    mode = np.empty(start, dtype=np.int8)
    for (at, m), nxt in zip(labels, [*(a for a, _ in labels[1:]), start], strict=True):
        mode[at:nxt] = m.code
    return Trial(
        time_s=np.arange(start) / RATE_HZ,
        thigh_angle_deg=angle,
        grf=force,
        mode=mode,
        metadata={"sample_rate_hz": repr(RATE_HZ), "source": "reference curves", "leg": "right"},
        name=name or f"reference-{incline}deg-{seed}",
    )
