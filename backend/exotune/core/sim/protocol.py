"""The trial protocol (paper section III) and the labelled trials it produces.

One trial: stand, walk, (shuffle), sit, stand up, walk, climb 15 stairs, walk, descend
15 stairs, walk, stand — each of the six transitions once, in the order W-S, S-W, W-SA,
SA-W, W-SD, SD-W. Every random number of the plan (segment lengths, per-stride values,
reaction delays) is drawn before anything is sampled, and the sensor noise comes from a
separate generator, so the continuous signal does not depend on the sample rate.

The stand-up cross-fades the foot's load from seated to standing over the whole movement;
for a light-seat subject (``draw_subject``) that load crosses the HS detector's threshold
partway up, at θ ≈ 40–60°, after θ has left the THR band: a heel strike the detector
reports, seconds after the seated thigh peak it must not be paired with.

Real transition moments (before the observer's delay): W-S / S-W at the start of the
sit-down / stand-up movement; W-SA / W-SD at the toe-off of the instrumented leg's first
stride onto the stairs; SA-W / SD-W at the toe-off of its first stride back on level ground.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..trial import FloatArray, Trial
from ..types import Mode, Transition
from .gait import (
    AngleFn,
    GaitSignal,
    GrfFn,
    Piece,
    blend_grf,
    bump_path,
    constant_grf,
    contact_grf,
    knot_path,
    stance_grf,
    stride_angle,
    with_sway,
)
from .subject import OUTLIER_KINDS, SubjectParams, draw_subject, truncated
from .templates import StrideTemplate, stride_templates
from .truth import TrueEvents, extract_truth

_SEGMENT_MODES = (
    Mode.WALK,
    Mode.SIT,
    Mode.WALK,
    Mode.STAIR_ASCENT,
    Mode.WALK,
    Mode.STAIR_DESCENT,
    Mode.WALK,
)


@dataclass(frozen=True, eq=False)
class SimulatedTrial:
    """A simulated trial, its exact events and its noise-free continuous signal."""

    trial: Trial
    truth: TrueEvents
    signal: GaitSignal


class _Builder:
    """Appends pieces in time order and records where the events are."""

    def __init__(self, subject: SubjectParams, rng: np.random.Generator) -> None:
        self.s, self.rng = subject, rng
        self.tpl = stride_templates()
        self.standing_deg = truncated(rng, subject.standing_deg, subject.standing_sd_deg)
        self.pieces: list[Piece] = []
        self.t, self.theta, self.vel = 0.0, self.standing_deg, 0.0
        self.stance: Mode | None = None  # None: standing on both feet
        self.last_stride_s = subject.stride_time_s
        self.heel_strikes: list[float] = []
        self.toe_offs: list[float] = []
        self.swings: list[tuple[float, float, Mode]] = []
        self.seated_peaks: list[float] = []
        self.real: list[tuple[Transition, float]] = []

    def _push(self, d: float, angle: AngleFn, grf: GrfFn, theta: float, vel: float = 0.0) -> None:
        """Append a piece from now to now + ``d`` that ends at angle ``theta``, velocity ``vel``."""
        self.pieces.append(Piece(self.t, self.t + d, angle, grf))
        self.t, self.theta, self.vel = self.t + d, theta, vel

    def hold(self, d: float, level_bw: float, sway_deg: float = 0.15) -> None:
        """Stand (or sit) still for ``d`` s with a slight postural sway."""
        t, th = self.t, self.theta
        angle = with_sway(knot_path([(t, th, 0.0), (t + d, th, 0.0)]), t, d, sway_deg, 0.3)
        self._push(d, angle, constant_grf(level_bw), th)

    def _stride_values(self, mode: Mode, foot: StrideTemplate) -> tuple[float, float, float, float]:
        s, r = self.s, self.rng
        g = s.gait(mode)
        stride_s = truncated(r, g.stride_s, g.stride_sd_s)
        mx = truncated(r, g.mhf_deg, g.mhf_sd_deg)
        icf2 = max(truncated(r, g.mhf_deg - g.hs_deg, g.hs_sd_deg), 0.5)
        mn = foot.min_deg + truncated(r, s.stance_min_offset_deg, s.stance_min_sd_deg)
        return stride_s, mn, mx, mx - icf2

    def stride(self, mode: Mode) -> float:
        """Add one stride whose swing is of ``mode``; return its toe-off time."""
        foot = self.tpl[self.stance or Mode.WALK]  # where the foot stands during stance
        stride_s, mn, mx, hs1 = self._stride_values(mode, foot)
        t_hs = self.t
        grf = stance_grf(foot, t_hs, stride_s)
        if self.stance is None:  # first step from standing: shift weight, then swing
            d1 = foot.tau_min * stride_s
            path = knot_path([(t_hs, self.theta, 0.0), (t_hs + d1, mn, 0.0)])
            self._push(d1, path, blend_grf(self._level(), grf, t_hs, d1), mn)
            keys = (max(self.theta, mn + 1.0), mn, mx, hs1)
        else:
            mn = min(mn, self.theta - 3.0)
            keys = (self.theta, mn, mx, hs1)
        end = t_hs + stride_s
        angle = stride_angle(foot, self.tpl[mode], t_hs, stride_s, keys)
        self._push(end - self.t, angle, grf, hs1, float(angle(np.array([end]))[1][0]))
        toe_off = t_hs + foot.stance_fraction * stride_s
        self.toe_offs.append(toe_off)
        self.swings.append((toe_off, end, mode))
        self.heel_strikes.append(end)
        self.stance, self.last_stride_s = mode, stride_s
        return toe_off

    def _level(self) -> GrfFn:
        return constant_grf(self.s.standing_grf_bw)

    def stop(self) -> None:
        """Come to a standstill on the foot that just landed."""
        stride_s, t = self.last_stride_s, self.t
        d = 0.7 * stride_s
        path = knot_path([(t, self.theta, self.vel), (t + d, self.standing_deg, 0.0)])
        landing = stance_grf(self.tpl[self.stance or Mode.WALK], t, stride_s)
        grf = blend_grf(landing, self._level(), t + 0.1 * stride_s, 0.35 * stride_s)
        self._push(d, path, grf, self.standing_deg)
        self.stance = None

    def shuffle(self) -> None:
        """One small adjusting step in place (a real, if tiny, swing and heel strike)."""
        r, th, t = self.rng, self.theta, self.t
        # Peak 12–16° (above the MHF detector's 10° floor), landing 1.5–3° lower.
        lift, icf2 = max(r.uniform(12.0, 16.0) - th, 8.0), r.uniform(1.5, 3.0)
        up_s, down_s = r.uniform(0.22, 0.3), r.uniform(0.1, 0.14)
        unload = blend_grf(self._level(), constant_grf(0.0), t, 0.15)
        self._push(0.15, knot_path([(t, th, 0.0), (t + 0.15, th, 0.0)]), unload, th)
        t, land = self.t, th + lift - icf2
        swing = bump_path(t, up_s + down_s, th, lift, icf2, up_s / (up_s + down_s))
        self._push(up_s + down_s, swing, constant_grf(0.0), land)
        self.toe_offs.append(t)
        self.swings.append((t, self.t, Mode.WALK))
        self.heel_strikes.append(self.t)
        t = self.t
        back = knot_path([(t, land, 0.0), (t + 0.5, self.standing_deg, 0.0)])
        self._push(0.5, back, contact_grf(t, self.s.standing_grf_bw), self.standing_deg)

    def _movement_scale(self) -> float:
        return max(truncated(self.rng, 1.0, self.s.sit_stand_duration_cv), 0.5)

    def sit_down(self) -> None:
        s, r, t = self.s, self.rng, self.t
        seat = truncated(r, s.seated_deg, s.seated_sd_deg)
        peak = seat + r.uniform(1.0, 2.0)
        knots = s.sit_path(t, self.theta, peak, self._movement_scale())
        dur = knots[-1][0] - t
        levels = constant_grf(s.standing_grf_bw), constant_grf(s.seated_grf_bw)
        self.real.append((Transition.W_S, t))
        self._push(dur, knot_path(knots), blend_grf(*levels, t, dur), peak)
        self.seated_peaks.append(self.t)
        t = self.t
        self._push(0.5, knot_path([(t, peak, 0.0), (t + 0.5, seat, 0.0)]), levels[1], seat)

    def stand_up(self) -> None:
        s, t = self.s, self.t
        knots = s.stand_path(t, self.theta, self.standing_deg, self._movement_scale())
        dur = knots[-1][0] - t
        levels = constant_grf(s.seated_grf_bw), constant_grf(s.standing_grf_bw)
        self.real.append((Transition.S_W, t))
        self._push(dur, knot_path(knots), blend_grf(*levels, t, dur), self.standing_deg)

    def walk(self, n_strides: int, mode: Mode = Mode.WALK) -> float:
        """Add ``n_strides`` strides of ``mode``; return the first one's toe-off."""
        first = self.stride(mode)
        for _ in range(n_strides - 1):
            self.stride(mode)
        return first


def _build(subject: SubjectParams, rng: np.random.Generator) -> _Builder:
    b, s = _Builder(subject, rng), subject
    walks = [int(k) for k in rng.integers(5, 10, size=4)]  # 5–9 strides per walk
    stairs = [int(k) for k in rng.integers(7, 9, size=2)]  # 15 steps ≈ 7–8 strides
    b.hold(rng.uniform(0.8, 1.5), s.standing_grf_bw)
    b.walk(walks[0])
    b.stop()
    b.hold(rng.uniform(0.5, 1.5), s.standing_grf_bw)
    if s.pre_sit_adjustment:
        for _ in range(int(rng.integers(2, 4))):
            b.shuffle()
            b.hold(rng.uniform(0.3, 0.6), s.standing_grf_bw)
    b.sit_down()
    b.hold(rng.uniform(2.0, 5.0), s.seated_grf_bw, sway_deg=0.3)
    b.stand_up()
    pause = rng.uniform(0.0, 1.0)
    if pause >= 0.1:
        b.hold(pause, s.standing_grf_bw)
    b.walk(walks[1])
    b.real.append((Transition.W_SA, b.walk(stairs[0], Mode.STAIR_ASCENT)))
    b.real.append((Transition.SA_W, b.walk(walks[2])))
    b.real.append((Transition.W_SD, b.walk(stairs[1], Mode.STAIR_DESCENT)))
    b.real.append((Transition.SD_W, b.walk(walks[3])))
    b.stop()
    b.hold(rng.uniform(0.8, 1.5), s.standing_grf_bw)
    return b


def simulate_trial(
    subject: SubjectParams,
    rng: np.random.Generator,
    *,
    sample_rate_hz: float = 100.0,
    trial_index: int = 1,
) -> SimulatedTrial:
    """Simulate one protocol trial of ``subject`` sampled at ``sample_rate_hz``.

    The trial's angle is what the device measures (misalignment and noise included), its
    GRF is in newtons, and its mode is the observer's ground truth: every sample labelled,
    changing at each real transition plus a reaction delay ~ N(mean, sd) clipped ≥ 0.05 s.
    Exactly two numbers are drawn from ``rng`` (the seeds of the plan and of the noise).
    """
    if not (sample_rate_hz > 0 and math.isfinite(sample_rate_hz)):
        raise ValueError("sample_rate_hz must be a positive number")
    plan_seed, noise_seed = (int(x) for x in rng.integers(0, 2**63, size=2))
    plan = np.random.default_rng(plan_seed)
    b = _build(subject, plan)
    mean, sd = subject.reaction_delay_s, subject.reaction_delay_sd_s
    delays = np.clip(plan.normal(mean, sd, size=len(b.real)), 0.05, max(mean + 3 * sd, 0.05))
    signal = GaitSignal(
        b.pieces,
        body_weight_n=subject.body_weight_n,
        gain=subject.misalignment_gain,
        offset_deg=subject.misalignment_offset_deg,
    )
    n = int(math.floor(signal.duration_s * sample_rate_hz + 1e-9)) + 1
    time_s: FloatArray = np.arange(n, dtype=np.float64) / sample_rate_hz
    noise = np.random.default_rng(noise_seed)
    angle = signal.thigh_angle_deg(time_s) + noise.normal(0.0, subject.angle_noise_sd_deg, n)
    grf = np.maximum(signal.grf_n(time_s) + noise.normal(0.0, subject.grf_noise_sd_n, n), 0.0)
    label_times = [t + float(d) for (_, t), d in zip(b.real, delays, strict=True)]
    segment = np.searchsorted(np.array(label_times), time_s, side="right")
    mode = np.array([m.code for m in _SEGMENT_MODES], dtype=np.int8)[segment]
    metadata = {
        "subject": subject.code,
        "exo_model": subject.exo_model,
        "sample_rate_hz": f"{sample_rate_hz:g}",
        "leg": "right",
        "source": "simulated",
        "profile": subject.profile,
    }
    if subject.outlier_kind:
        metadata["outlier_kind"] = subject.outlier_kind
    if subject.light_seat:
        metadata["habit"] = "light_seat"
    trial = Trial(
        time_s=time_s,
        thigh_angle_deg=angle,
        grf=grf,
        mode=mode,
        metadata=metadata,
        name=f"{subject.code}/trial-{trial_index:02d}",
    )
    truth = extract_truth(
        signal,
        heel_strikes_s=b.heel_strikes,
        toe_offs_s=b.toe_offs,
        swings=b.swings,
        seated_peaks_s=b.seated_peaks,
        real_transitions=b.real,
        label_times_s=label_times,
        segment_modes=_SEGMENT_MODES,
        band_deg=subject.band_measured_deg,
    )
    return SimulatedTrial(trial=trial, truth=truth, signal=signal)


def simulate_subject(
    subject: SubjectParams,
    rng: np.random.Generator,
    *,
    n_trials: int = 5,
    sample_rate_hz: float = 100.0,
) -> list[SimulatedTrial]:
    """Simulate ``n_trials`` protocol trials of one subject (trial-01, trial-02, …)."""
    return [
        simulate_trial(subject, rng, sample_rate_hz=sample_rate_hz, trial_index=i + 1)
        for i in range(n_trials)
    ]


def draw_cohort(
    n_subjects: int,
    *,
    seed: int,
    exo_model: str,
    profile: str,
    light_seat: bool = False,
) -> list[tuple[SubjectParams, int]]:
    """The subjects ``simulate_cohort`` makes, each with the seed of its trials' generator.

    Nothing is sampled: this is the cohort's deal alone, so one subject of a large cohort
    (``exotune device simulate --subject``) costs no more than drawing parameters.
    """
    if profile not in ("typical", "outlier", "mixed"):
        raise ValueError("profile must be 'typical', 'outlier' or 'mixed'")
    master = np.random.default_rng(seed)
    first_kind = int(master.integers(len(OUTLIER_KINDS)))
    out: list[tuple[SubjectParams, int]] = []
    n_outliers = 0
    for j in range(n_subjects):
        subject_seed, trials_seed = (int(x) for x in master.integers(0, 2**63, size=2))
        is_outlier = profile == "outlier" or (profile == "mixed" and j % 2 == 1)
        kind = None
        if is_outlier:
            kind = OUTLIER_KINDS[(first_kind + n_outliers) % len(OUTLIER_KINDS)]
            n_outliers += 1
        subject = draw_subject(
            np.random.default_rng(subject_seed),
            code=f"SIM-{j + 1:03d}",
            exo_model=exo_model,
            profile="outlier" if is_outlier else "typical",
            outlier_kind=kind,
            light_seat=light_seat,
        )
        out.append((subject, trials_seed))
    return out


def simulate_cohort(
    n_subjects: int,
    *,
    seed: int,
    exo_model: str,
    profile: str,
    sample_rate_hz: float = 100.0,
    n_trials: int = 5,
    on_subject: Callable[[], object] | None = None,
    light_seat: bool = False,
) -> list[tuple[SubjectParams, list[SimulatedTrial]]]:
    """Simulate a cohort ``SIM-001`` … fully determined by ``seed``.

    ``profile``: ``"typical"``, ``"outlier"`` or ``"mixed"`` (typical, outlier, typical, …).
    Outlier kinds are dealt in turn from a seeded starting kind, so that every four
    consecutive outliers cover the four kinds. ``on_subject`` is called after each
    subject (for progress bars). ``light_seat`` gives every subject a light seated foot
    (``draw_subject``); the cohort is otherwise the same as without it.
    """
    cohort: list[tuple[SubjectParams, list[SimulatedTrial]]] = []
    deal = draw_cohort(
        n_subjects, seed=seed, exo_model=exo_model, profile=profile, light_seat=light_seat
    )
    for subject, trials_seed in deal:
        trials = simulate_subject(
            subject,
            np.random.default_rng(trials_seed),
            n_trials=n_trials,
            sample_rate_hz=sample_rate_hz,
        )
        cohort.append((subject, trials))
        if on_subject is not None:
            on_subject()
    return cohort
