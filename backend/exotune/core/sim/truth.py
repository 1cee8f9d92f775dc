"""Exact event times of a simulated trial, found on its noise-free continuous signal."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from ..trial import FloatArray
from ..types import Mode, Transition
from .gait import GaitSignal

#: Grid step used to bracket maxima and crossings before refining them with brentq.
SEARCH_STEP_S = 0.001


@dataclass(frozen=True, eq=False)
class TrueEvents:
    """What really happened in a simulated trial (times in seconds).

    All angles and velocities are those of the noise-free *measured* signal
    (``GaitSignal.thigh_angle_deg``: misalignment included, no noise), i.e. what an
    ideal detector on the device would see.

    Attributes
    ----------
    heel_strikes_s, heel_strike_angle_deg
        GRF onsets (the instant the foot contacts) and θ there.
    toe_offs_s
        Ends of stance (GRF back to 0), one per swing.
    mhf_s, mhf_angle_deg, mhf_modes
        The swing-phase maximum of θ of every stride (and of every small shuffle step),
        θ there, and the mode of that swing. Sit-down peaks are not in this list.
    seated_peak_s, seated_peak_angle_deg
        Maximum of θ at the end of each sit-down movement.
    thr_up_s, thr_up_velocity_deg_s
        θ crossing the THR band's low bound upwards, and θ̇ at the crossing.
    thr_down_s, thr_down_velocity_deg_s
        θ crossing the band's high bound downwards, and θ̇ at the crossing.
    real_transitions
        ``(transition, time_s)`` at the real moments, before the observer's delay.
    label_times_s
        When the observer's label changes: real moment + reaction delay (same order).
    segments
        ``(mode, start_s, end_s)`` between real transitions, covering the trial.
    """

    heel_strikes_s: FloatArray
    heel_strike_angle_deg: FloatArray
    toe_offs_s: FloatArray
    mhf_s: FloatArray
    mhf_angle_deg: FloatArray
    mhf_modes: tuple[Mode, ...]
    seated_peak_s: FloatArray
    seated_peak_angle_deg: FloatArray
    thr_up_s: FloatArray
    thr_up_velocity_deg_s: FloatArray
    thr_down_s: FloatArray
    thr_down_velocity_deg_s: FloatArray
    real_transitions: tuple[tuple[Transition, float], ...]
    label_times_s: tuple[float, ...]
    segments: tuple[tuple[Mode, float, float], ...]

    def icf2_deg(self) -> FloatArray:
        """θ(MHF) − θ(next heel strike) for every MHF (NaN when no heel strike follows)."""
        nxt = np.searchsorted(self.heel_strikes_s, self.mhf_s, side="right")
        ok = nxt < len(self.heel_strikes_s)
        out = np.full(len(self.mhf_s), np.nan)
        out[ok] = self.mhf_angle_deg[ok] - self.heel_strike_angle_deg[nxt[ok]]
        return out


def bracketed_root(
    fn: Callable[[FloatArray], FloatArray], lo: FloatArray, hi: FloatArray, *, iterations: int = 16
) -> FloatArray:
    """Vectorized Illinois (regula falsi) for roots of ``fn`` bracketed by ``[lo, hi]``.

    The brackets come from a 1 ms grid and ``fn`` is smooth, so a dozen iterations reach
    ~1e-12 s; the root always stays inside its bracket.
    """
    a, b = np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)
    if len(a) == 0:
        return a
    fa, fb = fn(a), fn(b)
    for _ in range(iterations):
        denom = fb - fa
        c = np.where(denom != 0, b - fb * (b - a) / np.where(denom != 0, denom, 1.0), b)
        fc = fn(c)
        flip = np.sign(fc) != np.sign(fb)
        a, fa = np.where(flip, b, a), np.where(flip, fb, 0.5 * fa)
        b, fb = c, fc
    return b


def swing_maxima(signal: GaitSignal, swings: Sequence[tuple[float, float]]) -> FloatArray:
    """Time of the maximum of θ strictly inside each swing interval ``(start_s, end_s)``."""
    lo, hi = [], []
    for start, end in swings:
        grid = np.arange(start, end, SEARCH_STEP_S)[1:]
        i = int(np.argmax(signal.thigh_angle_deg(grid)))
        if i == 0 or i == len(grid) - 1:
            raise RuntimeError(f"no swing maximum inside ({start:.3f}, {end:.3f}) s")
        lo.append(grid[i - 1])
        hi.append(grid[i + 1])
    return bracketed_root(signal.thigh_velocity_deg_s, np.array(lo), np.array(hi))


def band_crossings(
    signal: GaitSignal,
    level_deg: float,
    *,
    upward: bool,
    grid: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Times at which θ crosses ``level_deg`` (upwards or downwards) and θ̇ there.

    ``grid`` = (times, θ at those times) spaced ``SEARCH_STEP_S``, to reuse one evaluation.
    """
    if grid is None:
        times = np.arange(0.0, signal.duration_s, SEARCH_STEP_S)
        grid = (times, signal.thigh_angle_deg(times))
    g = grid[1] - level_deg
    if upward:
        idx = np.flatnonzero((g[:-1] < 0) & (g[1:] >= 0))
    else:
        idx = np.flatnonzero((g[:-1] > 0) & (g[1:] <= 0))
    t = grid[0]
    times = bracketed_root(lambda x: signal.thigh_angle_deg(x) - level_deg, t[idx], t[idx + 1])
    return times, signal.thigh_velocity_deg_s(times)


def extract_truth(
    signal: GaitSignal,
    *,
    heel_strikes_s: Sequence[float],
    toe_offs_s: Sequence[float],
    swings: Sequence[tuple[float, float, Mode]],
    seated_peaks_s: Sequence[float],
    real_transitions: Sequence[tuple[Transition, float]],
    label_times_s: Sequence[float],
    segment_modes: Sequence[Mode],
    band_deg: tuple[float, float],
) -> TrueEvents:
    """Collect the exact events of a trial from its signal and its build record."""
    hs = np.asarray(heel_strikes_s, dtype=np.float64)
    mhf = swing_maxima(signal, [(a, b) for a, b, _ in swings])
    peaks = np.asarray(seated_peaks_s, dtype=np.float64)
    times = np.arange(0.0, signal.duration_s, SEARCH_STEP_S)
    grid = (times, signal.thigh_angle_deg(times))
    up_s, up_v = band_crossings(signal, band_deg[0], upward=True, grid=grid)
    down_s, down_v = band_crossings(signal, band_deg[1], upward=False, grid=grid)
    bounds = [0.0, *(t for _, t in real_transitions), signal.duration_s]
    segments = tuple((m, bounds[i], bounds[i + 1]) for i, m in enumerate(segment_modes))
    return TrueEvents(
        heel_strikes_s=hs,
        heel_strike_angle_deg=signal.thigh_angle_deg(hs),
        toe_offs_s=np.asarray(toe_offs_s, dtype=np.float64),
        mhf_s=mhf,
        mhf_angle_deg=signal.thigh_angle_deg(mhf),
        mhf_modes=tuple(m for _, _, m in swings),
        seated_peak_s=peaks,
        seated_peak_angle_deg=signal.thigh_angle_deg(peaks),
        thr_up_s=up_s,
        thr_up_velocity_deg_s=up_v,
        thr_down_s=down_s,
        thr_down_velocity_deg_s=down_v,
        real_transitions=tuple(real_transitions),
        label_times_s=tuple(float(t) for t in label_times_s),
        segments=segments,
    )
