"""Recordings shaped like a powered knee-ankle prosthesis's logs, made from gait not tuned here.

Issue 18 tried exotune on public logs of a powered knee-ankle prosthesis: 250 Hz, absolute
time stamps (epoch seconds), a thigh IMU angle in degrees, a load cell whose vertical force
is NEGATIVE in compression, and no word of the side. Those logs are not in this
repository; these generators re-shape two gait sources that were not made for the import
tests into that layout:

- :func:`opensim_walk`: the REAL level-walking recording of ``tests/data`` (OpenSim
  example data, gait2392 subject01 walk1: 60 Hz, force-plate GRF in N; provenance in the
  file), its one stride from heel strike to heel strike repeated;
- :func:`simulated_outlier`: a trial of the simulator's second profile (``outlier``), with
  sitting and stairs and the observer's labels.

:func:`prosthesis_log` resamples the source onto the log's clock (linear interpolation),
adds IMU and load-cell noise and a load-cell zero of a few newtons, flips the force
(compression negative) and writes epoch time stamps with microseconds. Its variants give
what real logs have: radians, a stuck IMU, NaN dropouts (short and long), a drifting rate.
The source trial is kept, so that what the import gives can be compared with it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

from exotune.core.events import EventKind, detect_events
from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import read_trial
from exotune.core.types import UNLABELLED, Mode

OPENSIM = Path(__file__).parent / "data" / "opensim_subject01_walk1.csv"
LOG_RATE_HZ = 250.0
#: The log's clock at its first sample: epoch seconds (2023-11-14), as a logger writes them.
EPOCH_S = 1_700_000_000.0
HEADER = "timestamp,thigh_angle,knee_angle,ankle_angle,loadcell_fx,loadcell_fz,battery_v,activity"
#: What the log's ``activity`` column calls each mode.
ACTIVITY = {
    Mode.WALK: "walking",
    Mode.SIT: "sitting",
    Mode.STAIR_ASCENT: "stairs_up",
    Mode.STAIR_DESCENT: "stairs_down",
}
VARIANTS = ("plain", "radians", "stuck", "nan_short", "nan_long", "drift")
#: The mapping a researcher writes for these logs (docs/import.md, the worked example).
MAPPING_TOML = """\
name = "prosthesis-log"
exo_model = "other"
leg = "unknown"                 # the logs do not say which side

[time]
column = "timestamp"
unit = "s"                      # epoch seconds
origin = "first"                # the trial starts at 0 s

[angle.unknown]
column = "thigh_angle"
unit = "deg"

[grf.unknown]
column = "loadcell_fz"
sign = -1                       # the load cell is negative in compression
unit = "N"

[labels]
column = "activity"
kind = "modes"
[labels.modes]
walking = "walk"
sitting = "sit"
stairs_up = "stair_ascent"
stairs_down = "stair_descent"
"""


@cache
def opensim_walk(strides: int = 8) -> Trial:
    """The real OpenSim recording's stride (heel strike to heel strike) ``strides`` times."""
    recording = read_trial(OPENSIM)
    events = detect_events(recording, (62.0, 75.0))
    hs = events.index[events.of_kind(EventKind.HS)]
    start, stop = int(hs[0]), int(hs[1])
    angle = np.tile(recording.thigh_angle_deg[start:stop], strides)
    grf = np.tile(recording.grf[start:stop], strides)
    rate = recording.sample_rate_hz
    # Start in the swing before a heel strike, as the recording does.
    lead = start
    angle = np.concatenate([recording.thigh_angle_deg[:lead], angle])
    grf = np.concatenate([recording.grf[:lead], grf])
    return Trial(
        time_s=np.arange(len(angle)) / rate,
        thigh_angle_deg=angle,
        grf=grf,
        mode=np.full(len(angle), Mode.WALK.code, dtype=np.int8),
        metadata={"sample_rate_hz": f"{rate:g}", "leg": "right", "source": "OpenSim, tiled"},
        name="opensim-walk",
    )


@cache
def simulated_outlier(seed: int = 11) -> Trial:
    """One trial of the simulator's second profile (``outlier``): every transition once."""
    cohort = simulate_cohort(1, seed=seed, exo_model="ewalk", profile="outlier", n_trials=1)
    return cohort[0][1][0].trial


@dataclass(frozen=True)
class Log:
    """A prosthesis-like log (its text) and what it was made from."""

    text: str
    source: Trial
    time_s: np.ndarray  # the log's sample times from its first stamp (s)
    variant: str


def _clock(duration_s: float, variant: str, rng: np.random.Generator) -> np.ndarray:
    """The log's sample times (s from the first): 250 Hz with ±0.2 ms jitter, or drifting."""
    if variant == "drift":  # the logger slows from 250 Hz to about 225 Hz over the file
        n = int(duration_s * LOG_RATE_HZ * 0.95)
        dt = (1.0 / LOG_RATE_HZ) * (1.0 + 0.11 * np.arange(n) / n)
        times = np.concatenate([[0.0], np.cumsum(dt)[:-1]])
        return times[times <= duration_s]
    n = int(math.floor(duration_s * LOG_RATE_HZ)) + 1
    jitter = rng.uniform(-0.0002, 0.0002, n)
    jitter[0] = 0.0
    return np.arange(n) / LOG_RATE_HZ + jitter


def _activity(source: Trial, time_s: np.ndarray) -> list[str]:
    """The source's ground-truth mode at each log sample (held), as the log names it."""
    if source.mode is None:
        return [""] * len(time_s)
    index = np.clip(np.searchsorted(source.time_s, time_s, side="right") - 1, 0, len(source) - 1)
    codes = source.mode[index]
    return ["" if c == UNLABELLED else ACTIVITY[Mode.from_code(int(c))] for c in codes.tolist()]


def prosthesis_log(source: Trial, *, variant: str = "plain", seed: int = 0) -> Log:
    """``source`` re-shaped as a prosthesis log (see the module docstring).

    Variants: ``plain``; ``radians`` (the IMU angle in radians); ``stuck`` (the IMU holds
    one value for 3 s mid-file); ``nan_short`` (load-cell dropouts of 2-5 samples, at most
    20 ms); ``nan_long`` (one of 0.5 s); ``drift`` (the rate slows by about 10 %).
    """
    if variant not in VARIANTS:
        raise ValueError(f"variant must be one of {VARIANTS}")
    rng = np.random.default_rng(seed)
    duration = float(source.time_s[-1] - source.time_s[0])
    time_s = _clock(duration, variant, rng)
    at = source.time_s[0] + time_s
    angle = np.interp(at, source.time_s, source.thigh_angle_deg) + rng.normal(0, 0.1, len(at))
    force_n = np.interp(at, source.time_s, source.grf)
    fz = -force_n + 3.5 + rng.normal(0.0, 1.5, len(at))  # compression negative, zero +3.5 N
    fx = 0.08 * force_n + rng.normal(0.0, 1.0, len(at))
    knee = 5.0 + 0.8 * np.clip(angle, 0, None) + rng.normal(0, 0.1, len(at))
    ankle = -0.2 * angle + rng.normal(0, 0.1, len(at))
    if variant == "radians":
        angle = np.radians(angle)
    if variant == "stuck":
        k = len(angle) // 2
        angle[k : k + int(3.0 * LOG_RATE_HZ)] = angle[k]
    fz_text = [f"{v:.2f}" for v in fz.tolist()]
    if variant == "nan_short":
        for k in np.linspace(200, len(fz) - 200, 6).astype(int).tolist():
            for j in range(k, k + 2 + k % 4):
                fz_text[j] = "NaN"
    if variant == "nan_long":
        k = len(fz) // 3
        for j in range(k, k + int(0.5 * LOG_RATE_HZ)):
            fz_text[j] = "NaN"
    activity = _activity(source, at)
    rows = [HEADER]
    for k in range(len(at)):
        rows.append(
            ",".join(
                (
                    f"{EPOCH_S + time_s[k]:.6f}",
                    f"{angle[k]:.5f}" if variant == "radians" else f"{angle[k]:.3f}",
                    f"{knee[k]:.3f}",
                    f"{ankle[k]:.3f}",
                    f"{fx[k]:.2f}",
                    fz_text[k],
                    "36.0",
                    activity[k],
                )
            )
        )
    return Log("\n".join(rows) + "\n", source, time_s, variant)


def heel_strikes_s(trial: Trial) -> np.ndarray:
    """Heel-strike times (s from the trial's start) by the core's detectors, eWalk band."""
    events = detect_events(trial, (62.0, 75.0))
    return events.times(EventKind.HS) - trial.time_s[0]


def write_logs(folder: Path, source: Trial, variants: tuple[str, ...] = ("plain",)) -> list[Path]:
    """Write one log per variant as ``folder/log_<variant>.csv``."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, variant in enumerate(variants):
        path = folder / f"log_{variant}.csv"
        path.write_text(prosthesis_log(source, variant=variant, seed=k).text)
        paths.append(path)
    return paths
