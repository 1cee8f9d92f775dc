"""Continuous-time synthesis of one leg's thigh angle and vertical GRF.

A simulated trial is a chain of *pieces* — one stride, a standing hold, a
sit-down, a shuffle step — each a function of continuous time that returns the
anatomical thigh angle θ, its analytic velocity θ̇ and the vertical GRF in body
weights. Nothing is sampled here: ``protocol.py`` evaluates the chain at
``k / sample_rate_hz``, so the signal is the same function of time at every
sample rate.

Notes
-----
Stride shapes are the normative templates of ``templates.py``. A stride is warped
piecewise-affinely in amplitude between its four key points (heel strike, stance
minimum, MHF, next heel strike); the cuts lie at extrema of the template, where
θ̇ = 0, so the warp keeps θ smooth. Where two
pieces meet with different slopes, ``GaitSignal`` adds a small cubic correction
on either side (at most 5 % of each piece, 40 ms) that makes θ C1.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .templates import StrideTemplate

FloatArray = npt.NDArray[np.float64]
AngleFn = Callable[[FloatArray], tuple[FloatArray, FloatArray]]
GrfFn = Callable[[FloatArray], FloatArray]
#: A knot of a smooth path: (time_s, angle_deg, velocity_deg_s); acceleration is 0 at knots.
Knot = tuple[float, float, float]

#: Heel-strike sharpening: GRF reaches ≥ 0.3 BW within ~10 ms of contact (Bovi's 1 % grid
#: is 15 ms on stairs, too coarse for a crisp onset).
ONSET_BW = 0.3
ONSET_TAU_S = 0.004
_BLEND_FRACTION = 0.05
_BLEND_MAX_S = 0.04


# -- smooth paths -------------------------------------------------------------------------


def quintic(
    t: FloatArray, t0: float, d: float, p0: float, v0: float, p1: float, v1: float
) -> tuple[FloatArray, FloatArray]:
    """Quintic Hermite from (p0, v0) to (p1, v1) over ``d`` s, zero acceleration at both ends.

    With ``v0 = v1 = (p1 - p0) / d`` it is exactly linear; with ``v0 = v1 = 0`` it is the
    minimum-jerk profile.
    """
    s = np.clip((np.asarray(t) - t0) / d, 0.0, 1.0)
    s2, s3 = s * s, s * s * s
    h = s3 * (10 - 15 * s + 6 * s2)
    dh = 30 * s2 * (1 - s) ** 2
    g0 = s - 6 * s3 + 8 * s2 * s2 - 3 * s3 * s2
    dg0 = 1 - 18 * s2 + 32 * s3 - 15 * s2 * s2
    g1 = -4 * s3 + 7 * s2 * s2 - 3 * s3 * s2
    dg1 = -12 * s2 + 28 * s3 - 15 * s2 * s2
    p = p0 + (p1 - p0) * h + d * (v0 * g0 + v1 * g1)
    v = (p1 - p0) * dh / d + v0 * dg0 + v1 * dg1
    return p, v


def smoothstep(t: FloatArray, t0: float, d: float) -> FloatArray:
    """Minimum-jerk ramp from 0 at ``t0`` to 1 at ``t0 + d`` (clipped outside)."""
    return quintic(t, t0, d, 0.0, 0.0, 1.0, 0.0)[0]


def knot_path(knots: Sequence[Knot]) -> AngleFn:
    """Piecewise quintic Hermite through ``knots`` (C2: acceleration 0 at every knot)."""
    times = np.array([k[0] for k in knots])

    def angle(t: FloatArray) -> tuple[FloatArray, FloatArray]:
        seg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(knots) - 2)
        theta, vel = np.empty_like(t), np.empty_like(t)
        for j in np.unique(seg):
            m = seg == j
            (ta, pa, va), (tb, pb, vb) = knots[j], knots[j + 1]
            theta[m], vel[m] = quintic(t[m], ta, tb - ta, pa, va, pb, vb)
        return theta, vel

    return angle


def with_sway(path: AngleFn, t0: float, d: float, amp_deg: float, freq_hz: float) -> AngleFn:
    """Add a slow postural sway that fades in and out (zero value and slope at both ends)."""

    def angle(t: FloatArray) -> tuple[FloatArray, FloatArray]:
        theta, vel = path(t)
        u = np.clip(np.asarray(t) - t0, 0.0, d)
        w, dw = np.sin(math.pi * u / d) ** 2, math.pi / d * np.sin(2.0 * math.pi * u / d)
        phase = 2.0 * math.pi * freq_hz * u
        s, ds = np.sin(phase), 2.0 * math.pi * freq_hz * np.cos(phase)
        return theta + amp_deg * s * w, vel + amp_deg * (ds * w + s * dw)

    return angle


def bump_path(
    t0: float, d: float, base_deg: float, lift_deg: float, drop_deg: float, peak_fraction: float
) -> AngleFn:
    """A small swing: from rest at ``base_deg`` up by ``lift_deg``, then down ``drop_deg``.

    sin²-shaped rise and fall with zero velocity at both ends; the peak (at
    ``peak_fraction · d``) has a finite curvature like a real swing maximum.
    """
    tp = peak_fraction * d

    def angle(t: FloatArray) -> tuple[FloatArray, FloatArray]:
        u = np.clip(np.asarray(t, dtype=np.float64) - t0, 0.0, d)
        rise = u <= tp
        x = np.where(rise, u / tp, (u - tp) / (d - tp)) * (math.pi / 2.0)
        s2, ds2 = np.sin(x) ** 2, np.sin(2.0 * x) * (math.pi / 2.0)
        theta = np.where(rise, base_deg + lift_deg * s2, base_deg + lift_deg - drop_deg * s2)
        vel = np.where(rise, lift_deg * ds2 / tp, -drop_deg * ds2 / (d - tp))
        return theta, vel

    return angle


def _band_gates(
    start: float, end: float, band: tuple[float, float], margin: float
) -> tuple[float, float]:
    lo, hi = min(band) - margin, max(band) + margin
    a, b = (lo, hi) if end > start else (hi, lo)
    if not (min(start, end) + 1.0 < lo and hi < max(start, end) - 1.0):
        raise ValueError(f"movement {start:.1f} → {end:.1f} deg does not span the band {band}")
    return a, b


def band_gate_margin_deg(speed_deg_s: float) -> float:
    """Stretch before and after the THR band that is crossed at constant speed (deg).

    80 ms of constant velocity before the band lets the device's causal velocity filter
    settle, so ICF-3 reads the band speed; at least 1°, at most 4°.
    """
    return float(np.clip(0.08 * speed_deg_s, 1.0, 4.0))


def band_path(
    t0: float,
    start_deg: float,
    end_deg: float,
    band_deg: tuple[float, float],
    speed_deg_s: float,
    *,
    lead_speed_deg_s: float,
    tail_speed_deg_s: float,
) -> list[Knot]:
    """Knots of a sit-down or stand-up that crosses ``band_deg`` at a constant speed.

    From rest at ``start_deg`` the thigh reaches the band's near gate (band ±
    ``band_gate_margin_deg``) at a mean speed ``lead_speed_deg_s``, crosses the band and
    the far gate at ``speed_deg_s``, and comes to rest at ``end_deg`` at a mean speed
    ``tail_speed_deg_s``. Each of the three legs is a quintic Hermite (acceleration 0 at
    the knots), monotone as long as the band speed is at most 2.5 × either mean speed.
    """
    if speed_deg_s > 2.5 * min(lead_speed_deg_s, tail_speed_deg_s):
        raise ValueError("band speed above 2.5 × the lead or tail mean speed: θ would overshoot")
    a, b = _band_gates(start_deg, end_deg, band_deg, band_gate_margin_deg(speed_deg_s))
    v = math.copysign(speed_deg_s, end_deg - start_deg)
    t1 = t0 + abs(a - start_deg) / lead_speed_deg_s
    t2 = t1 + abs(b - a) / speed_deg_s
    t3 = t2 + abs(end_deg - b) / tail_speed_deg_s
    return [(t0, start_deg, 0.0), (t1, a, v), (t2, b, v), (t3, end_deg, 0.0)]


#: Sit-down: at least this mean speed from standing to the THR band, so the thigh enters
#: the band ≈ 0.6–0.8 s after the movement starts (the observer labels W-S at the start +
#: ~0.3 s, and the FSM must follow within one gait cycle).
SIT_LEAD_MIN_SPEED_DEG_S = 80.0
#: Sit-down: settle from the band into the seat at this fraction of the band speed.
SIT_TAIL_RATIO, SIT_TAIL_MIN_SPEED_DEG_S = 0.5, 10.0
#: Stand-up: mean speed from seat to band and from band to standing, relative to the
#: band speed, and its floor (a slow stand-up still reaches the band within ~0.5 s).
STAND_RATIO, STAND_MIN_SPEED_DEG_S = 0.6, 30.0


def sit_down_knots(
    t0: float,
    start_deg: float,
    peak_deg: float,
    band_deg: tuple[float, float],
    speed_deg_s: float,
    lead_ratio: float,
) -> list[Knot]:
    """Sit-down: brisk flexion to the band, ``speed_deg_s`` through it, slow settling."""
    return band_path(
        t0,
        start_deg,
        peak_deg,
        band_deg,
        speed_deg_s,
        lead_speed_deg_s=max(lead_ratio * speed_deg_s, SIT_LEAD_MIN_SPEED_DEG_S),
        tail_speed_deg_s=max(SIT_TAIL_RATIO * speed_deg_s, SIT_TAIL_MIN_SPEED_DEG_S),
    )


def stand_up_knots(
    t0: float, start_deg: float, end_deg: float, band_deg: tuple[float, float], speed_deg_s: float
) -> list[Knot]:
    """Stand-up: through the band at ``speed_deg_s`` (θ̇ = −speed), smooth before and after."""
    outer = max(STAND_RATIO * speed_deg_s, STAND_MIN_SPEED_DEG_S)
    return band_path(
        t0,
        start_deg,
        end_deg,
        band_deg,
        speed_deg_s,
        lead_speed_deg_s=outer,
        tail_speed_deg_s=outer,
    )


# -- strides ------------------------------------------------------------------------------


def stride_angle(
    foot: StrideTemplate,
    swing: StrideTemplate,
    t_hs: float,
    stride_s: float,
    keys_deg: tuple[float, float, float, float],
) -> AngleFn:
    """θ of one stride from the heel strike at ``t_hs`` to the next.

    ``keys_deg`` = (θ at this HS, stance minimum, MHF, θ at the next HS). The stance down
    to the minimum follows the template of where the foot stands (``foot``), the rest
    (push-off, swing, MHF, landing) the template of the mode the swing goes into
    (``swing``), time-stretched to fit; each of the three segments is an affine copy of
    the template's segment, and the cuts lie at template extrema (θ̇ = 0), so θ stays C1.
    """
    hs0, mn, mx, hs1 = keys_deg
    if not (mn < hs0 and mn < mx and hs1 < mx):
        raise ValueError(f"stride key angles must be HS > min < MHF > next HS, got {keys_deg}")
    g1 = (mn - hs0) / (foot.min_deg - foot.hs_deg)
    g2 = (mx - mn) / (swing.mhf_deg - swing.min_deg)
    g3 = (hs1 - mx) / (swing.hs_deg - swing.mhf_deg)
    stretch = (1.0 - swing.tau_min) / (1.0 - foot.tau_min)

    def angle(t: FloatArray) -> tuple[FloatArray, FloatArray]:
        tau = (np.asarray(t, dtype=np.float64) - t_hs) / stride_s
        theta, vel = np.empty_like(tau), np.empty_like(tau)
        stance = tau < foot.tau_min
        u, du = foot.angle(tau[stance])
        theta[stance] = hs0 + g1 * (u - foot.hs_deg)
        vel[stance] = g1 * du / stride_s
        rest = ~stance
        tau_b = swing.tau_min + (tau[rest] - foot.tau_min) * stretch
        u, du = swing.angle(tau_b)
        rising = tau_b < swing.tau_mhf
        theta[rest] = np.where(rising, mn + g2 * (u - swing.min_deg), mx + g3 * (u - swing.mhf_deg))
        vel[rest] = np.where(rising, g2, g3) * du * stretch / stride_s
        return theta, vel

    return angle


def stance_grf(tpl: StrideTemplate, t_hs: float, stride_s: float) -> GrfFn:
    """GRF (body weights) of the stance that starts at ``t_hs``; 0 before it and in swing."""
    stance_s = tpl.stance_fraction * stride_s

    def grf(t: FloatArray) -> FloatArray:
        dt = np.asarray(t) - t_hs
        base = tpl.stance_grf_bw(dt / stride_s)
        fade = np.clip((0.25 * stance_s - dt) / (0.1 * stance_s), 0.0, 1.0)
        onset = ONSET_BW * (1.0 - np.exp(-np.maximum(dt, 0.0) / ONSET_TAU_S)) * fade
        return np.where(dt >= 0, np.maximum(base, onset), 0.0)

    return grf


def constant_grf(level_bw: float) -> GrfFn:
    """A constant load (standing, seated)."""
    return lambda t: np.full(np.shape(t), level_bw)


def blend_grf(first: GrfFn, second: GrfFn, t0: float, d: float) -> GrfFn:
    """Cross-fade from ``first`` to ``second`` with a minimum-jerk weight over [t0, t0 + d]."""

    def grf(t: FloatArray) -> FloatArray:
        w = smoothstep(t, t0, d)
        return (1.0 - w) * first(t) + w * second(t)

    return grf


def contact_grf(t_hs: float, level_bw: float) -> GrfFn:
    """Load after a small shuffle step: a fast exponential rise from 0 at ``t_hs``."""
    return lambda t: level_bw * (1.0 - np.exp(-np.maximum(np.asarray(t) - t_hs, 0.0) / 0.004))


# -- the assembled signal -----------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Piece:
    """One stretch of the signal over ``[t0_s, t1_s]``."""

    t0_s: float
    t1_s: float
    angle: AngleFn
    grf_bw: GrfFn


class GaitSignal:
    """The noise-free continuous-time signals of one simulated trial.

    ``thigh_angle_deg`` is what a perfect sensor on the exoskeleton reads:
    ``gain · θ_true + offset`` (the subject's misalignment); ``true_thigh_angle_deg``
    is the anatomical angle.
    """

    def __init__(
        self,
        pieces: Sequence[Piece],
        *,
        body_weight_n: float,
        gain: float = 1.0,
        offset_deg: float = 0.0,
    ) -> None:
        self.pieces = tuple(pieces)
        self.body_weight_n = body_weight_n
        self.gain = gain
        self.offset_deg = offset_deg
        self._starts = np.array([p.t0_s for p in self.pieces])
        self._joints: list[tuple[float, float, float, float]] = []  # (time, slope step, wl, wr)
        for left, right in zip(self.pieces[:-1], self.pieces[1:], strict=True):
            b = np.array([right.t0_s])
            (ya, va), (yb, vb) = left.angle(b), right.angle(b)
            if abs(ya[0] - yb[0]) > 1e-6 or abs(left.t1_s - right.t0_s) > 1e-9:
                raise RuntimeError(f"pieces do not join at t = {right.t0_s:.4f} s")
            wl = min(_BLEND_FRACTION * (left.t1_s - left.t0_s), _BLEND_MAX_S)
            wr = min(_BLEND_FRACTION * (right.t1_s - right.t0_s), _BLEND_MAX_S)
            if abs(vb[0] - va[0]) > 1e-9:
                self._joints.append((right.t0_s, (vb[0] - va[0]) / 2.0, wl, wr))
        self._joint_arrays = tuple(
            np.array([j[i] for j in self._joints], dtype=np.float64) for i in range(4)
        )

    @property
    def duration_s(self) -> float:
        """End time of the last piece."""
        return self.pieces[-1].t1_s

    def _piece_index(self, t: FloatArray) -> npt.NDArray[np.intp]:
        idx = np.searchsorted(self._starts, t, side="right") - 1
        return np.clip(idx, 0, len(self.pieces) - 1)

    def true_angle(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Anatomical θ (deg) and θ̇ (deg/s) at times ``t``."""
        t = np.asarray(t, dtype=np.float64)
        idx = self._piece_index(t)
        theta, vel = np.empty_like(t), np.empty_like(t)
        for i in np.unique(idx):
            m = idx == i
            theta[m], vel[m] = self.pieces[i].angle(t[m])
        if self._joints:
            # Correction windows never overlap, so t is in at most the right window of the
            # joint before it (−k·x·(1 − x/wr)²) and the left window of the one after it
            # (+k·x·(1 − |x|/wl)²).
            b, k, wl, wr = self._joint_arrays
            j = np.searchsorted(b, t, side="right")
            for jj, widths, sign in ((j - 1, wr, -1.0), (j, wl, 1.0)):
                jc = np.clip(jj, 0, len(b) - 1)
                x = t - b[jc]
                w = widths[jc]
                ok = (jj >= 0) & (jj < len(b)) & (np.abs(x) <= w)
                xo, wo, ko = x[ok], w[ok], k[jc[ok]]
                q = 1.0 - np.abs(xo) / wo
                theta[ok] += sign * ko * xo * q * q
                vel[ok] += sign * ko * (q * q - 2.0 * np.abs(xo) * q / wo)
        return theta, vel

    def true_thigh_angle_deg(self, t: FloatArray) -> FloatArray:
        """Anatomical thigh angle (deg)."""
        return self.true_angle(t)[0]

    def thigh_angle_deg(self, t: FloatArray) -> FloatArray:
        """Thigh angle as the device measures it, without noise (deg)."""
        return self.gain * self.true_angle(t)[0] + self.offset_deg

    def thigh_velocity_deg_s(self, t: FloatArray) -> FloatArray:
        """Exact derivative of ``thigh_angle_deg`` (deg/s)."""
        return self.gain * self.true_angle(t)[1]

    def grf_n(self, t: FloatArray) -> FloatArray:
        """Vertical GRF under the instrumented foot without noise (N)."""
        t = np.asarray(t, dtype=np.float64)
        idx = self._piece_index(t)
        out = np.empty_like(t)
        for i in np.unique(idx):
            m = idx == i
            out[m] = self.pieces[i].grf_bw(t[m])
        return out * self.body_weight_n
