"""Simulated subjects: their parameters and the distributions they are drawn from.

Where the numbers come from (``/work/shared/reference/README.md``, Bovi 2011 young
unless said otherwise):

==============================  ==========================================================
natural walking                 stride 0.98 ± 0.11 s, stance 61 %, thigh at HS 24.9 ± 3.1°,
                                at MHF 27.2 ± 3.5°, ICF-2 ≈ 2–3°, θ̇ +206 / −126 deg/s
stair ascent                    stride 1.50 ± 0.19 s; MHF 40–48° (Reznick 2021, 20–35°
                                stairs) to 55–60° (Bovi, steeper stairs); ICF-2 ≈ 0–4°
stair descent                   stride 1.25 ± 0.20 s; MHF ≈ 22–30°, HS 13–16°, ICF-2 13–19°
sit / stand                     the hip passes the 62–75° band at about 40–70 deg/s within a
                                1.5–2.5 s movement; seated thigh ≈ 85–95°
==============================  ==========================================================

Typical subjects are kept inside safety margins around the paper's default thresholds
(Table I, ``ThresholdSet.default``) so that those thresholds work for them, as the paper
reports for its population: walking MHF ≪ W-SA, walking ICF-2 below SD-W and W-SD,
stair-descent ICF-2 ≥ W-SD + 2°, stair-ascent MHF between SA-W + 2° and the THR band's
low bound − 2°. Per-stride values are ``mean + sd · clip(N(0, 1), −2, 2)``, so the
margins hold for every stride, not just on average.

Sitting down and standing up are parametrized by the thigh speed through the THR band
(what ICF-3 measures), typical 45–62 / 45–65 deg/s; the movement durations follow from
it and the geometry (``SubjectParams.sit_down_s``, ``stand_up_s``, ≈ 1.4–2.6 s). The
observer labels W-S at the *start* of the sit-down (+ reaction delay), and the FSM can
only switch when θ enters the band, so the sit-down flexes briskly (≥ 80 deg/s mean)
up to 4° before the band and enters it ≈ 0.6–0.8 s after starting; it then crosses the
band at the band speed and settles slowly into the seat.

Habits of typical subjects: 15 % shuffle before sitting (and sit a little slower,
42–50 deg/s), 15 % climb stairs running-like (ascent stride 0.85–1.05 s).

On request only (``draw_subject(light_seat=True)``), a *light seat*: the seated foot
carries 3–6 % of body weight instead of 20–30 %, below the HS detector's release level
(0.075 × the stance peak of ≈ 1.1 BW), as on the held-out recordings of issue 16. The
seated thigh peak (85–95°) is then detected as an MHF, and the foot's loading while
standing up as a heel strike. It is not drawn at random and not an outlier kind: the
default thresholds work for such a subject (an outlier is one they fail), and a fifth
kind would change the deal of every outlier cohort (docs/reproduction.md).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ..types import THR_BAND_DEG, Mode
from .gait import Knot, sit_down_knots, stand_up_knots

PROFILES: tuple[str, ...] = ("typical", "outlier")
OUTLIER_KINDS: tuple[str, ...] = (
    "low_stair_flexion",
    "small_step_descent",
    "slow_sit",
    "misaligned",
)
#: Seated load on the instrumented foot of a light-seat subject (body weights).
LIGHT_SEAT_GRF_BW = (0.03, 0.06)
GRAVITY_M_S2 = 9.81
#: Clip of the standard normal used for every per-stride / per-trial draw.
CLIP_SD = 2.0
#: Trial-to-trial coefficient of variation of the sit-down and stand-up durations.
DURATION_CV = 0.05

#: Typical stair-ascent MHF (mean range, stride sd range), deg. eWalk: the window
#: [SA-W + 2, band low − 2] = [53.2, 60]; the mean stays 2 sd inside it. autonomyo: that
#: window is empty (SA-W 51.21 + 2 > 55 − 2), so the mean sits in the middle of
#: [51.21, 55] with a small stride sd: ≥ 1.5° above SA-W and ≥ 0.7° below the band.
_ASCENT_MHF = {"ewalk": ((55.3, 57.8), (0.4, 0.8)), "autonomyo": ((53.3, 53.7), (0.25, 0.3))}
#: Typical stair-descent ICF-2 (mean range), deg: ≥ W-SD (10.37 / 13.37) + 2 + 2 sd.
_DESCENT_ICF2 = {"ewalk": (14.0, 18.0), "autonomyo": (17.0, 19.5)}
#: Encoder noise sd range, deg (smaller on autonomyo, whose ascent window is narrow).
_ANGLE_NOISE = {"ewalk": (0.1, 0.3), "autonomyo": (0.1, 0.2)}


class GaitParams(NamedTuple):
    """Stride parameters of one mode: means and stride-to-stride sds."""

    stride_s: float
    stride_sd_s: float
    mhf_deg: float
    mhf_sd_deg: float
    hs_deg: float
    hs_sd_deg: float


@dataclass(frozen=True)
class SubjectParams:
    """Everything that defines one simulated subject (right leg instrumented).

    Attributes
    ----------
    code, exo_model, profile, outlier_kind
        Pseudonymous code (``"SIM-007"``), ``"ewalk"`` or ``"autonomyo"``, ``"typical"``
        or ``"outlier"``, and the outlier's kind (one of ``OUTLIER_KINDS``) or None.
    body_mass_kg
        Sets the GRF scale (N = kg · 9.81 · body weights).
    stride_time_s, ascent_stride_time_s, descent_stride_time_s
        Mean stride (HS to HS) time per mode; ``*_sd_s`` the stride-to-stride sd.
    walk_mhf_deg, ascent_mhf_deg, descent_mhf_deg
        Mean thigh angle at maximum swing flexion per mode (ICF-1); ``*_mhf_sd_deg`` sd.
    walk_hs_deg, ascent_hs_deg, descent_hs_deg
        Mean thigh angle at heel strike per mode. Per stride the next HS angle is
        ``MHF_i − (mhf − hs) + N(0, hs_sd)``, so ``*_hs_sd_deg`` is the sd of ICF-2.
    stance_min_offset_deg, stance_min_sd_deg
        Shift of the stance-phase extension minimum from the template's, and its sd.
    standing_deg, seated_deg
        Thigh angle standing still / seated; ``*_sd_deg`` the trial-to-trial sd.
    sit_band_velocity_deg_s, stand_band_velocity_deg_s
        True thigh speed through the THR band when sitting down / standing up (the
        stand-up crosses at minus that). Together with the geometry they set the
        movement durations ``sit_down_s`` / ``stand_up_s`` (properties).
    sit_lead_speed_ratio
        Mean thigh speed from standing to the band relative to the band speed (at least
        ``gait.SIT_LEAD_MIN_SPEED_DEG_S``): the thigh flexes briskly, then slows through the
        band and settles into the seat.
    sit_stand_duration_cv
        Trial-to-trial coefficient of variation of both movements (speeds scale by 1/f).
    standing_grf_bw, seated_grf_bw
        Load on the instrumented foot standing still / seated, in body weights. The
        stand-up cross-fades from the one to the other over the whole movement.
    angle_noise_sd_deg, grf_noise_sd_n
        White sensor noise on the measured angle and GRF.
    misalignment_offset_deg, misalignment_gain
        Measured angle = gain · true angle + offset.
    pre_sit_adjustment
        A few small shuffling steps before sitting down.
    running_stairs
        Short, fast stair-ascent strides.
    light_seat
        A record, like ``outlier_kind``: ``draw_subject(light_seat=True)`` drew
        ``seated_grf_bw`` from ``LIGHT_SEAT_GRF_BW`` (below the HS release level).
    reaction_delay_s, reaction_delay_sd_s
        The observer's labelling delay after each real transition.
    """

    code: str
    exo_model: str
    profile: str
    outlier_kind: str | None
    body_mass_kg: float
    stride_time_s: float
    stride_time_sd_s: float
    ascent_stride_time_s: float
    ascent_stride_time_sd_s: float
    descent_stride_time_s: float
    descent_stride_time_sd_s: float
    walk_mhf_deg: float
    walk_mhf_sd_deg: float
    walk_hs_deg: float
    walk_hs_sd_deg: float
    ascent_mhf_deg: float
    ascent_mhf_sd_deg: float
    ascent_hs_deg: float
    ascent_hs_sd_deg: float
    descent_mhf_deg: float
    descent_mhf_sd_deg: float
    descent_hs_deg: float
    descent_hs_sd_deg: float
    stance_min_offset_deg: float
    stance_min_sd_deg: float
    standing_deg: float
    standing_sd_deg: float
    seated_deg: float
    seated_sd_deg: float
    sit_band_velocity_deg_s: float
    stand_band_velocity_deg_s: float
    sit_lead_speed_ratio: float
    sit_stand_duration_cv: float
    standing_grf_bw: float
    seated_grf_bw: float
    angle_noise_sd_deg: float
    grf_noise_sd_n: float
    misalignment_offset_deg: float = 0.0
    misalignment_gain: float = 1.0
    pre_sit_adjustment: bool = False
    running_stairs: bool = False
    light_seat: bool = False
    reaction_delay_s: float = 0.3
    reaction_delay_sd_s: float = 0.1

    def __post_init__(self) -> None:
        if self.exo_model not in THR_BAND_DEG:
            raise ValueError(f"unknown exoskeleton model {self.exo_model!r}")
        if self.profile not in PROFILES:
            raise ValueError(f"profile must be one of {PROFILES}, got {self.profile!r}")
        if self.outlier_kind is not None and self.outlier_kind not in OUTLIER_KINDS:
            raise ValueError(f"outlier_kind must be one of {OUTLIER_KINDS} or None")
        if self.misalignment_gain <= 0 or self.body_mass_kg <= 0:
            raise ValueError("misalignment_gain and body_mass_kg must be positive")
        if min(self.angle_noise_sd_deg, self.grf_noise_sd_n, self.reaction_delay_sd_s) < 0:
            raise ValueError("noise and delay sds must be ≥ 0")
        for name in ("stride_time_s", "ascent_stride_time_s", "descent_stride_time_s"):
            if getattr(self, name) <= 0.3:
                raise ValueError(f"{name} must exceed 0.3 s")
        if min(self.sit_band_velocity_deg_s, self.stand_band_velocity_deg_s) <= 0:
            raise ValueError("band velocities must be positive speeds (deg/s)")

    def gait(self, mode: Mode) -> GaitParams:
        """Stride parameters of one locomotion mode (not ``Mode.SIT``)."""
        if mode is Mode.WALK:
            return GaitParams(
                self.stride_time_s, self.stride_time_sd_s, self.walk_mhf_deg,
                self.walk_mhf_sd_deg, self.walk_hs_deg, self.walk_hs_sd_deg,
            )  # fmt: skip
        if mode is Mode.STAIR_ASCENT:
            return GaitParams(
                self.ascent_stride_time_s, self.ascent_stride_time_sd_s, self.ascent_mhf_deg,
                self.ascent_mhf_sd_deg, self.ascent_hs_deg, self.ascent_hs_sd_deg,
            )  # fmt: skip
        if mode is Mode.STAIR_DESCENT:
            return GaitParams(
                self.descent_stride_time_s, self.descent_stride_time_sd_s, self.descent_mhf_deg,
                self.descent_mhf_sd_deg, self.descent_hs_deg, self.descent_hs_sd_deg,
            )  # fmt: skip
        raise ValueError(f"no strides in mode {mode.value!r}")

    @property
    def body_weight_n(self) -> float:
        """Body weight in newtons."""
        return self.body_mass_kg * GRAVITY_M_S2

    @property
    def band_measured_deg(self) -> tuple[float, float]:
        """The exoskeleton's THR band (in measured angles)."""
        return THR_BAND_DEG[self.exo_model]

    @property
    def band_true_deg(self) -> tuple[float, float]:
        """The exoskeleton's THR band expressed as anatomical thigh angles."""
        lo, hi = THR_BAND_DEG[self.exo_model]
        off, gain = self.misalignment_offset_deg, self.misalignment_gain
        return ((lo - off) / gain, (hi - off) / gain)

    @property
    def sit_down_s(self) -> float:
        """Mean duration of the sit-down movement (standing still to seated peak)."""
        peak = self.seated_deg + SEAT_OVERSHOOT_DEG
        return self.sit_path(0.0, self.standing_deg, peak)[-1][0]

    @property
    def stand_up_s(self) -> float:
        """Mean duration of the stand-up movement (seated to standing still)."""
        return self.stand_path(0.0, self.seated_deg, self.standing_deg)[-1][0]

    def sit_path(
        self, t0: float, start_deg: float, peak_deg: float, scale: float = 1.0
    ) -> list[Knot]:
        """Knots of a sit-down from ``t0``; ``scale`` > 1 makes it slower (speeds / scale)."""
        v = self.sit_band_velocity_deg_s / scale
        return sit_down_knots(
            t0, start_deg, peak_deg, self.band_true_deg, v, self.sit_lead_speed_ratio
        )

    def stand_path(
        self, t0: float, start_deg: float, end_deg: float, scale: float = 1.0
    ) -> list[Knot]:
        """Knots of a stand-up from ``t0``; ``scale`` > 1 makes it slower."""
        v = self.stand_band_velocity_deg_s / scale
        return stand_up_knots(t0, start_deg, end_deg, self.band_true_deg, v)


#: Mean overshoot of the thigh at the end of the sit-down (per trial U(1, 2)°); it settles
#: back into the seat over 0.5 s.
SEAT_OVERSHOOT_DEG = 1.5


def truncated(rng: np.random.Generator, mean: float, sd: float) -> float:
    """Draw ``mean + sd · clip(N(0, 1), −CLIP_SD, CLIP_SD)``."""
    return mean + sd * float(np.clip(rng.standard_normal(), -CLIP_SD, CLIP_SD))


def draw_subject(
    rng: np.random.Generator,
    *,
    code: str,
    exo_model: str,
    profile: str = "typical",
    outlier_kind: str | None = None,
    light_seat: bool = False,
) -> SubjectParams:
    """Draw a simulated subject.

    ``light_seat`` draws the seated foot load from ``LIGHT_SEAT_GRF_BW`` (see the module
    docstring). It is drawn after every other parameter, so the subject is otherwise the
    one drawn without it from the same ``rng``.

    The typical parameters are always drawn first; an outlier then overrides those of
    its kind (picked from ``rng`` when ``outlier_kind`` is None):

    - ``low_stair_flexion``: ascent MHF U(40, 46)°, below W-SA (50.52°);
    - ``small_step_descent``: descent ICF-2 U(6, 8)°, below W-SD and SD-W;
    - ``slow_sit``: pre-sit shuffles, and sit-down / stand-up that cross the THR band at
      U(9, 16) deg/s (below W-S = 23.32 deg/s) — still reaching the band briskly, so a
      tuned W-S threshold can catch it in time;
    - ``misaligned``: measured = gain · true + offset, gain U(1.25, 1.35), offset U(3, 6)°
      (autonomyo-style, paper section II-C), which raises every MHF.
    """
    exo = exo_model.strip().lower()
    if exo not in THR_BAND_DEG:
        raise ValueError(f"unknown exoskeleton model {exo_model!r}")
    if profile not in PROFILES:
        raise ValueError(f"profile must be one of {PROFILES}, got {profile!r}")
    if outlier_kind is not None and (profile != "outlier" or outlier_kind not in OUTLIER_KINDS):
        raise ValueError(f"outlier_kind needs profile 'outlier' and one of {OUTLIER_KINDS}")

    def u(lo: float, hi: float) -> float:
        return float(rng.uniform(lo, hi))

    def n(mean: float, sd: float, lo: float, hi: float) -> float:
        return float(np.clip(rng.normal(mean, sd), lo, hi))

    mass = n(70.0, 12.0, 45.0, 110.0)
    stride, asc_stride, desc_stride = (
        n(0.98, 0.11, 0.80, 1.25),  # Bovi natural
        n(1.50, 0.19, 1.15, 1.90),  # Bovi ascending
        n(1.25, 0.20, 0.95, 1.60),  # Bovi descending
    )
    cv = u(0.015, 0.03)  # stride-time coefficient of variation
    walk_mhf = n(27.2, 3.5, 20.0, 35.0)  # Bovi 27.2 ± 3.5
    walk_icf2 = u(2.0, 3.5)  # Bovi 2.6; ≤ 3.5 + 2 · 0.8 < SD-W 9.62 − 2
    walk_sds = u(0.7, 1.2), u(0.5, 0.8)
    (a_lo, a_hi), (sd_lo, sd_hi) = _ASCENT_MHF[exo]
    asc_mhf, asc_icf2 = u(a_lo, a_hi), u(1.5, 3.0)  # ICF-2 ascent ≈ 0–4
    asc_sds = u(sd_lo, sd_hi), u(0.2, 0.35)
    desc_hs, desc_icf2 = u(11.0, 15.0), u(*_DESCENT_ICF2[exo])  # HS 13–16, ICF-2 13–19
    desc_sds = u(0.6, 1.0), u(0.4, 0.6)
    min_offset, min_sd = n(0.0, 2.0, -4.0, 4.0), u(0.3, 0.7)
    standing, standing_sd = u(1.0, 6.0), u(0.3, 1.0)
    seated, seated_sd = u(85.0, 95.0), u(0.5, 1.5)
    sit_v, stand_v = u(45.0, 62.0), u(45.0, 65.0)  # deg/s through the THR band
    standing_grf, seated_grf = u(0.45, 0.55), u(0.2, 0.3)  # seated ≥ 15 % of stance peak
    angle_noise, grf_noise_bw = u(*_ANGLE_NOISE[exo]), u(0.008, 0.012)  # GRF ≈ 1 % BW
    pre_sit, running = bool(rng.random() < 0.15), bool(rng.random() < 0.15)
    delay, delay_sd = u(0.25, 0.35), u(0.08, 0.12)  # observer: ≈ 0.3 ± 0.1 s
    if running:
        asc_stride = u(0.85, 1.05)
    if pre_sit:
        sit_v = u(42.0, 50.0)  # a slower, still typical sit after shuffling
    lead_ratio = u(1.4, 1.7)
    gain, offset = 1.0, 0.0

    kind = outlier_kind
    if profile == "outlier" and kind is None:
        kind = OUTLIER_KINDS[int(rng.integers(len(OUTLIER_KINDS)))]
    if kind == "low_stair_flexion":
        asc_mhf, asc_sds = u(40.0, 46.0), (u(0.6, 1.0), asc_sds[1])
    elif kind == "small_step_descent":
        desc_hs, desc_icf2 = u(14.0, 18.0), u(6.0, 8.0)
        desc_sds = (desc_sds[0], u(0.3, 0.5))
    elif kind == "slow_sit":
        pre_sit = True
        sit_v, stand_v = u(9.0, 16.0), u(9.0, 16.0)
    elif kind == "misaligned":
        gain, offset = u(1.25, 1.35), u(3.0, 6.0)
    if light_seat:
        seated_grf = u(*LIGHT_SEAT_GRF_BW)

    subject = SubjectParams(
        code=code,
        exo_model=exo,
        profile=profile,
        outlier_kind=kind,
        body_mass_kg=mass,
        stride_time_s=stride,
        stride_time_sd_s=cv * stride,
        ascent_stride_time_s=asc_stride,
        ascent_stride_time_sd_s=cv * asc_stride,
        descent_stride_time_s=desc_stride,
        descent_stride_time_sd_s=cv * desc_stride,
        walk_mhf_deg=walk_mhf,
        walk_mhf_sd_deg=walk_sds[0],
        walk_hs_deg=walk_mhf - walk_icf2,
        walk_hs_sd_deg=walk_sds[1],
        ascent_mhf_deg=asc_mhf,
        ascent_mhf_sd_deg=asc_sds[0],
        ascent_hs_deg=asc_mhf - asc_icf2,
        ascent_hs_sd_deg=asc_sds[1],
        descent_mhf_deg=desc_hs + desc_icf2,
        descent_mhf_sd_deg=desc_sds[0],
        descent_hs_deg=desc_hs,
        descent_hs_sd_deg=desc_sds[1],
        stance_min_offset_deg=min_offset,
        stance_min_sd_deg=min_sd,
        standing_deg=standing,
        standing_sd_deg=standing_sd,
        seated_deg=seated,
        seated_sd_deg=seated_sd,
        sit_band_velocity_deg_s=sit_v,
        stand_band_velocity_deg_s=stand_v,
        sit_lead_speed_ratio=lead_ratio,
        sit_stand_duration_cv=DURATION_CV,
        standing_grf_bw=standing_grf,
        seated_grf_bw=seated_grf,
        angle_noise_sd_deg=angle_noise,
        grf_noise_sd_n=grf_noise_bw * mass * GRAVITY_M_S2,
        misalignment_offset_deg=offset,
        misalignment_gain=gain,
        pre_sit_adjustment=pre_sit,
        running_stairs=running,
        light_seat=light_seat,
        reaction_delay_s=delay,
        reaction_delay_sd_s=delay_sd,
    )
    return subject
