"""Normative stride templates: mean thigh angle and vertical GRF per locomotion mode.

Read from the package's ``templates.csv`` (Bovi 2011 young: natural walking and stair
descent, GRF of all three; Reznick 2021: 35° stair ascent — Bovi's ascent thigh curve
does not close over the cycle). Each thigh curve is made periodic (its small drift over
the cycle removed) and low-passed to ``N_HARMONICS`` Fourier harmonics (≤ 0.15° from the
data), which leaves one swing maximum per stride and an analytic derivative.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from importlib.resources import files

import numpy as np
import numpy.typing as npt
from scipy.optimize import brentq

from ..types import Mode

FloatArray = npt.NDArray[np.float64]

#: Stance fraction (foot strike to toe-off), Bovi 2011 young (reference summary table).
STANCE_FRACTION: dict[Mode, float] = {
    Mode.WALK: 0.606,
    Mode.STAIR_ASCENT: 0.664,
    Mode.STAIR_DESCENT: 0.677,
}
N_HARMONICS = 12

_COLUMN = {Mode.WALK: "walk", Mode.STAIR_ASCENT: "ascent", Mode.STAIR_DESCENT: "descent"}


@dataclass(frozen=True, eq=False)
class StrideTemplate:
    """Mean thigh curve and GRF of one mode over one stride (τ = 0 at foot strike)."""

    mode: Mode
    cos_deg: FloatArray
    sin_deg: FloatArray
    tau_min: float
    tau_mhf: float
    hs_deg: float
    min_deg: float
    mhf_deg: float
    stance_fraction: float
    grf_bw: FloatArray
    grf_end_pct: float

    def angle(self, tau: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Return θ (deg) and dθ/dτ (deg per stride) at stride phases ``tau``."""
        k = np.arange(len(self.cos_deg), dtype=np.float64)
        arg = 2.0 * math.pi * np.multiply.outer(np.asarray(tau, dtype=np.float64), k)
        c, s = np.cos(arg), np.sin(arg)
        theta = c @ self.cos_deg + s @ self.sin_deg
        dtheta = (s @ (-self.cos_deg * k) + c @ (self.sin_deg * k)) * 2.0 * math.pi
        return theta, dtheta

    def stance_grf_bw(self, tau: FloatArray) -> FloatArray:
        """Bovi's GRF (body weights) with its loaded part stretched onto the stance fraction."""
        pct = np.asarray(tau) * self.grf_end_pct / self.stance_fraction
        grf = np.interp(pct, np.arange(101.0), self.grf_bw)
        return np.where((pct >= 0) & (pct < self.grf_end_pct), np.maximum(grf, 0.0), 0.0)


def _read_csv() -> dict[str, FloatArray]:
    text = files("exotune.core.sim").joinpath("templates.csv").read_text(encoding="utf-8")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("#")]
    header = lines[0].split(",")
    data = np.array([[float(x) for x in ln.split(",")] for ln in lines[1:]], dtype=np.float64)
    return {name: data[:, i] for i, name in enumerate(header)}


def _extremum(tpl: StrideTemplate, lo: float, hi: float, *, maximum: bool) -> float:
    grid = np.linspace(lo, hi, 4001)
    theta, _ = tpl.angle(grid)
    i = int(np.argmax(theta) if maximum else np.argmin(theta))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
    return float(brentq(lambda x: float(tpl.angle(np.array([x]))[1][0]), a, b, xtol=1e-12))


@lru_cache(maxsize=1)
def stride_templates() -> dict[Mode, StrideTemplate]:
    """Load the three stride templates from the package's ``templates.csv``."""
    cols = _read_csv()
    tau = cols["pct"] / 100.0
    out: dict[Mode, StrideTemplate] = {}
    for mode, key in _COLUMN.items():
        raw = cols[f"{key}_thigh_deg"]
        closed = (raw - (raw[-1] - raw[0]) * tau)[:-1]  # remove the small drift, drop 100 %
        coef = np.fft.rfft(closed)[: N_HARMONICS + 1] / len(closed)
        cos_deg = 2.0 * coef.real
        sin_deg = -2.0 * coef.imag
        cos_deg[0] /= 2.0
        grf = cols[f"{key}_grf_bw"]
        peak = int(np.argmax(grf))
        sf = STANCE_FRACTION[mode]
        end = float(peak + int(np.flatnonzero(grf[peak:] <= 0.005)[0]))
        tpl = StrideTemplate(mode, cos_deg, sin_deg, 0, 0, 0, 0, 0, sf, grf, end)
        tau_mhf = _extremum(tpl, sf, 1.0, maximum=True)
        tau_min = _extremum(tpl, 0.2, tau_mhf - 0.05, maximum=False)
        (hs, mn, mx), _ = tpl.angle(np.array([0.0, tau_min, tau_mhf]))
        out[mode] = StrideTemplate(
            mode, cos_deg, sin_deg, tau_min, tau_mhf, float(hs), float(mn), float(mx), sf, grf, end
        )
    return out
