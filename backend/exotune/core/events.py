"""Gait-event detectors: maximum hip flexion (MHF), heel strike (HS), THR band entries.

The detectors see θ, θ̇, GRF and their own settings only — never the FSM state
or the thresholds. A subject's event streams are therefore built once and
replayed through the FSM for every threshold candidate during tuning.

Each event carries the value of its instantaneous characteristic feature:

========  ==========================================  =======
kind      value                                        ICF
========  ==========================================  =======
MHF       θ at maximum hip flexion (deg)               ICF-1
HS        θ(MHF) − θ(HS) (deg) with the MHF of this    ICF-2
          heel strike's swing; NaN if there is none
THR_UP    θ̇ when θ enters the band from below (deg/s)  ICF-3
THR_DOWN  θ̇ when θ enters the band from above (deg/s)  ICF-3
========  ==========================================  =======

The MHF of a heel strike's swing is the last MHF since the previous heel strike,
provided it is at most ``DetectorConfig.icf2_max_mhf_age_s`` (1 s) old. Without
the age bound a heel strike paired with any earlier MHF: a subject whose seated
foot is lighter than the HS release level has the seated thigh peak (θ ≈ 88°)
detected as an MHF, and the loading of that foot while standing up is a heel
strike, 3–8 s later and ≈ 30–45° lower: ICF-2 far above th[W-SD], a false
stair descent after every stand-up. A swing's MHF is at most 0.27 s before its
heel strike on every simulated stride.

The MHF detector itself is left as it is: no causal test tells a seated peak
from a swing's at the peak (the foot unloads 0.03–0.48 s before it, as in a
swing, 0–0.72 s, and the sit-down flexes faster than the arming velocity; a cap
on θ would have to pass between a misaligned sensor's stair MHFs, up to 78°
simulated, and a seated thigh, 85–95°). What follows tells them apart: a swing
ends in a heel strike, a seated peak in seconds of sitting. So the FSM judges an
MHF at the heel strike that pairs with it (:func:`swing_confirmed`), and a
seated peak not at all, even when W-S was missed and the FSM is in walk while
seated (docs/architecture.md 2.2).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np
import numpy.typing as npt
from scipy import signal

from .signals import (
    causal_derivative,
    hysteresis_state,
    rising_edges,
    thigh_velocity,
    velocity_filter,
)
from .trial import Trial
from .types import DetectorConfig

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


class EventKind(IntEnum):
    """Kinds of gait events; the integer order is the order of events on one sample."""

    MHF = 0
    HS = 1
    THR_UP = 2
    THR_DOWN = 3


@dataclass(frozen=True, eq=False)
class EventStream:
    """Time-ordered events of one trial.

    Attributes
    ----------
    index
        Sample index at which each event is detected (causal: known at that sample).
    time_s
        Time of that sample.
    kind
        ``EventKind`` values.
    value
        The event's ICF value (see module docstring).
    angle_deg
        θ at the event sample.
    n_samples
        Number of samples of the trial (for timelines).
    grf_reference
        The GRF reference level the HS detector used (trial unit).
    """

    index: IntArray
    time_s: FloatArray
    kind: npt.NDArray[np.int8]
    value: FloatArray
    angle_deg: FloatArray
    n_samples: int
    grf_reference: float

    def __len__(self) -> int:
        return len(self.index)

    def of_kind(self, kind: EventKind) -> npt.NDArray[np.bool_]:
        """Boolean mask of the events of one kind."""
        return np.asarray(self.kind == int(kind))

    def times(self, kind: EventKind) -> FloatArray:
        """Times (s) of the events of one kind."""
        return self.time_s[self.of_kind(kind)]


def grf_reference_level(grf: FloatArray, config: DetectorConfig) -> float:
    """Return the GRF reference level: ``config.grf_reference`` or the trial percentile."""
    if config.grf_reference is not None:
        return float(config.grf_reference)
    level = float(np.percentile(grf, config.hs_reference_percentile)) if len(grf) else 0.0
    if not np.isfinite(level) or level <= 0:
        raise ValueError("GRF never rises above zero: heel strikes cannot be detected")
    return level


def _accept_with_refractory(
    candidates: IntArray, time_s: FloatArray, refractory_s: float
) -> IntArray:
    """Keep candidates at least ``refractory_s`` after the last kept one."""
    kept: list[int] = []
    last_t = -np.inf
    for k in candidates.tolist():
        t = time_s[k]
        if t - last_t >= refractory_s:
            kept.append(k)
            last_t = t
    return np.asarray(kept, dtype=np.int64)


def mhf_band(acceleration: FloatArray, config: DetectorConfig, sample_rate_hz: float) -> FloatArray:
    """Adaptive MHF band: θ̇ at which the peak is ``lead_s`` ahead, given the deceleration."""
    lead = config.lead_s(sample_rate_hz)
    return np.clip(-acceleration * lead, config.mhf_velocity_band_deg_s, config.mhf_max_band_deg_s)


def _mhf_indices(
    angle: FloatArray,
    velocity: FloatArray,
    loaded: npt.NDArray[np.bool_],
    time_s: FloatArray,
    config: DetectorConfig,
    sample_rate_hz: float,
) -> IntArray:
    n = len(angle)
    if n < 2:
        return np.zeros(0, dtype=np.int64)
    acceleration = causal_derivative(velocity, sample_rate_hz, config.acceleration_cutoff_hz)
    band = mhf_band(acceleration, config, sample_rate_hz)
    crossing = np.zeros(n, dtype=np.bool_)
    crossing[1:] = (velocity[:-1] > band[:-1]) & (velocity[1:] <= band[1:])
    crossing &= angle >= config.mhf_min_angle_deg
    if config.mhf_requires_swing:
        crossing &= ~loaded
    candidates = np.flatnonzero(crossing)
    # Armed: θ̇ reached the arming velocity at some sample after the last MHF.
    arm_count = np.cumsum(velocity >= config.mhf_arm_velocity_deg_s)
    kept: list[int] = []
    last_k = -1
    last_t = -np.inf
    for k in candidates.tolist():
        armed = arm_count[k] - (arm_count[last_k] if last_k >= 0 else 0) > 0
        if armed and time_s[k] - last_t >= config.mhf_refractory_s:
            kept.append(k)
            last_k, last_t = k, time_s[k]
    return np.asarray(kept, dtype=np.int64)


def detect_events(
    trial: Trial,
    thr_band_deg: tuple[float, float],
    config: DetectorConfig | None = None,
    *,
    thigh_angle_deg: FloatArray | None = None,
) -> EventStream:
    """Detect MHF, HS and THR events of one trial (vectorized).

    Parameters
    ----------
    trial
        The trial; its ``thigh_velocity_deg_s`` is used when present, else θ̇ is
        estimated with :func:`~exotune.core.signals.thigh_velocity`.
    thr_band_deg
        The THR band ``(low, high)`` of the exoskeleton.
    config
        Detector settings; defaults to ``DetectorConfig()``.
    thigh_angle_deg
        Use this angle instead of the trial's (e.g. after misalignment mapping).

    Returns
    -------
    EventStream
        Events sorted by sample index, then by ``EventKind``.
    """
    cfg = config or DetectorConfig()
    angle = trial.thigh_angle_deg if thigh_angle_deg is None else thigh_angle_deg
    fs = trial.sample_rate_hz
    if trial.thigh_velocity_deg_s is not None and thigh_angle_deg is None:
        velocity = trial.thigh_velocity_deg_s
    else:
        velocity = thigh_velocity(angle, fs, cfg.velocity_cutoff_hz)
    time_s = trial.time_s
    reference = grf_reference_level(trial.grf, cfg)

    loaded = hysteresis_state(
        trial.grf, cfg.hs_threshold_fraction * reference, cfg.hs_release_fraction * reference
    )
    hs = _accept_with_refractory(rising_edges(loaded), time_s, cfg.hs_refractory_s)
    mhf = _mhf_indices(angle, velocity, loaded, time_s, cfg, fs)

    low, high = thr_band_deg
    h = cfg.thr_hysteresis_deg
    thr_up = rising_edges(hysteresis_state(angle, low, low - h))
    thr_down = rising_edges(~hysteresis_state(angle, high + h, high))

    index = np.concatenate([mhf, hs, thr_up, thr_down])
    kind = np.concatenate(
        [
            np.full(len(a), int(k), dtype=np.int8)
            for a, k in zip((mhf, hs, thr_up, thr_down), EventKind, strict=True)
        ]
    )
    order = np.lexsort((kind, index))
    index, kind = index[order], kind[order]
    value = np.where(kind <= EventKind.HS, angle[index], velocity[index]).astype(np.float64)
    value[kind == EventKind.HS] = _icf2(kind, angle[index], time_s[index], cfg.icf2_max_mhf_age_s)
    return EventStream(
        index=index,
        time_s=time_s[index],
        kind=kind,
        value=value,
        angle_deg=angle[index].astype(np.float64),
        n_samples=len(trial),
        grf_reference=reference,
    )


def _icf2(
    kind: npt.NDArray[np.int8],
    angle_at_event: FloatArray,
    time_at_event: FloatArray,
    max_age_s: float,
) -> FloatArray:
    """ICF-2 for every HS: θ at the MHF of its swing minus θ at this HS (NaN without one).

    The MHF of its swing is the last MHF since the previous HS, if at most ``max_age_s``
    before this HS (see the module docstring).
    """
    out: list[float] = []
    last_mhf, last_mhf_t = np.nan, -np.inf
    for k, theta, t in zip(
        kind.tolist(), angle_at_event.tolist(), time_at_event.tolist(), strict=True
    ):
        if k == EventKind.MHF:
            last_mhf, last_mhf_t = theta, t
        elif k == EventKind.HS:
            out.append(last_mhf - theta if t - last_mhf_t <= max_age_s else np.nan)
            last_mhf = np.nan
    return np.asarray(out, dtype=np.float64)


def swing_confirmed(events: EventStream) -> EventStream:
    """The events as the FSM judges them: each swing's MHF at the heel strike that ends it.

    An MHF counts for the FSM once a heel strike pairs with it, i.e. the heel strike has a
    finite ICF-2 (:func:`_icf2`: the last MHF since the previous heel strike, at most
    ``icf2_max_mhf_age_s`` before it). That MHF moves to the heel strike's sample, just
    before it (same value, ICF-1; ``angle_deg`` of that sample). Every other MHF is
    dropped: one no heel strike follows within the bound, such as the seated thigh peak of
    a light seat (3.3–7.7 s before the stand-up's loading), or the earlier of two MHFs of
    one swing.

    Notes
    -----
    Maximum hip flexion is a swing event, and a swing ends in a heel strike. A seated
    peak looks like a swing's peak at the moment it happens (module docstring), but no
    heel strike follows it. Judged at its peak, it switched a FSM still in walk (a sit-down
    whose W-S was missed) to stair ascent while seated, and the FSM stayed there through the
    stand-up (issue 16; docs/architecture.md 2.1). The cost: W-SA and SA-W switch at the
    heel strike after the peak instead of at it, 0.04–0.27 s later on simulated swings.
    """
    kind, value = events.kind, events.value
    keep = kind != EventKind.MHF
    index, time_s, angle = events.index.copy(), events.time_s.copy(), events.angle_deg.copy()
    last = -1
    for i, (k, v) in enumerate(zip(kind.tolist(), value.tolist(), strict=True)):
        if k == EventKind.MHF:
            last = i
        elif k == EventKind.HS:
            if last >= 0 and np.isfinite(v):
                keep[last] = True
                index[last], time_s[last], angle[last] = index[i], time_s[i], angle[i]
            last = -1
    order = np.lexsort((kind[keep], index[keep]))
    return EventStream(
        index=index[keep][order],
        time_s=time_s[keep][order],
        kind=kind[keep][order],
        value=value[keep][order],
        angle_deg=angle[keep][order],
        n_samples=events.n_samples,
        grf_reference=events.grf_reference,
    )


class OnlineDetector:
    """Sample-by-sample twin of :func:`detect_events`, for the device.

    It needs a fixed ``config.grf_reference`` (a device cannot know the
    percentile of a trial that has not finished). Fed the same samples, it
    emits exactly the events of :func:`detect_events` run with that reference.
    """

    def __init__(
        self,
        thr_band_deg: tuple[float, float],
        config: DetectorConfig,
        sample_rate_hz: float,
    ) -> None:
        if config.grf_reference is None:
            raise ValueError("online detection needs DetectorConfig.grf_reference")
        self._cfg = config
        self._fs = sample_rate_hz
        self._b, self._a = velocity_filter(sample_rate_hz, config.velocity_cutoff_hz)
        self._zi = np.zeros(2)
        self._ba, self._aa = velocity_filter(sample_rate_hz, config.acceleration_cutoff_hz)
        self._zi_acc = np.zeros(2)
        self._lead_s = config.lead_s(sample_rate_hz)
        self._prev_band = np.nan
        self._low, self._high = thr_band_deg
        ref = config.grf_reference
        self._hs_on = config.hs_threshold_fraction * ref
        self._hs_off = config.hs_release_fraction * ref
        self._k = -1
        self._prev_angle = np.nan
        self._prev_velocity = np.nan
        self._loaded = False
        self._thr_up_state = False
        self._thr_down_state = False
        self._armed = False
        self._last_mhf_t = -np.inf
        self._last_hs_t = -np.inf
        self._last_mhf_angle = np.nan

    @property
    def samples_seen(self) -> int:
        """Number of samples consumed so far."""
        return self._k + 1

    @property
    def stance(self) -> bool:
        """True while the foot is loaded as the HS detector sees it (from a heel strike on).

        The state of the GRF hysteresis after the last sample: it turns True at a heel
        strike (or at the first sample, if loaded) and False once GRF falls to the
        release level. With ``mhf_requires_swing`` no MHF can happen while it is True.
        """
        return self._loaded

    @property
    def below_thr_band(self) -> bool:
        """True when θ is below the THR band and the next entry from below would count."""
        return not self._thr_up_state

    @property
    def above_thr_band(self) -> bool:
        """True when θ is above the THR band and the next entry from above would count."""
        return not self._thr_down_state

    def update(
        self,
        time_s: float,
        thigh_angle_deg: float,
        grf: float,
        thigh_velocity_deg_s: float | None = None,
    ) -> list[tuple[EventKind, float]]:
        """Consume one sample; return the events detected at it as ``(kind, value)``."""
        self._k += 1
        first = self._k == 0
        angle = float(thigh_angle_deg)
        velocity = self._velocity(first, angle, thigh_velocity_deg_s)
        band = self._mhf_band(first, velocity)
        # The loaded state first: the MHF detector reads it (no MHF in stance).
        hs_now = self._detect_heel_strike(first, time_s, grf)
        events: list[tuple[EventKind, float]] = []
        if self._detect_mhf(first, time_s, angle, velocity, band):
            events.append((EventKind.MHF, angle))
        if hs_now:
            events.append((EventKind.HS, self._icf2(time_s, angle)))
            self._last_hs_t = time_s
            self._last_mhf_angle = np.nan
        up, down = self._detect_thr_entries(first, angle)
        if up:
            events.append((EventKind.THR_UP, velocity))
        if down:
            events.append((EventKind.THR_DOWN, velocity))
        self._prev_angle = angle
        self._prev_velocity = velocity
        self._prev_band = band
        return events

    def _velocity(self, first: bool, angle: float, given: float | None) -> float:
        """θ̇ of this sample: the given one, else the filtered derivative of θ."""
        if given is not None:
            return float(given)
        diff = 0.0 if first else (angle - self._prev_angle) * self._fs
        out, self._zi = signal.lfilter(self._b, self._a, [diff], zi=self._zi)
        return float(out[0])

    def _mhf_band(self, first: bool, velocity: float) -> float:
        """The adaptive MHF band of this sample (:func:`mhf_band`, one sample at a time)."""
        cfg = self._cfg
        dv = 0.0 if first else (velocity - self._prev_velocity) * self._fs
        acc, self._zi_acc = signal.lfilter(self._ba, self._aa, [dv], zi=self._zi_acc)
        return float(
            np.clip(
                -float(acc[0]) * self._lead_s, cfg.mhf_velocity_band_deg_s, cfg.mhf_max_band_deg_s
            )
        )

    def _detect_heel_strike(self, first: bool, time_s: float, grf: float) -> bool:
        """Step the GRF hysteresis; True at a rising edge outside the HS refractory period."""
        was_loaded = self._loaded
        if first:
            self._loaded = grf >= self._hs_on
        elif grf >= self._hs_on:
            self._loaded = True
        elif grf <= self._hs_off:
            self._loaded = False
        hs_now = (not first) and self._loaded and not was_loaded
        return hs_now and not time_s - self._last_hs_t < self._cfg.hs_refractory_s

    def _detect_mhf(
        self, first: bool, time_s: float, angle: float, velocity: float, band: float
    ) -> bool:
        """True when θ̇ falls into the band, armed, in swing and outside the refractory period."""
        cfg = self._cfg
        if velocity >= cfg.mhf_arm_velocity_deg_s:
            self._armed = True
        found = (
            not first
            and self._prev_velocity > self._prev_band
            and velocity <= band
            and angle >= cfg.mhf_min_angle_deg
            and not (cfg.mhf_requires_swing and self._loaded)
            and self._armed
            and time_s - self._last_mhf_t >= cfg.mhf_refractory_s
        )
        if found:
            self._armed = False
            self._last_mhf_t = time_s
            self._last_mhf_angle = angle
        return found

    def _icf2(self, time_s: float, angle: float) -> float:
        """ICF-2 of a heel strike now: with the MHF of its swing (:func:`_icf2`), else NaN."""
        if time_s - self._last_mhf_t <= self._cfg.icf2_max_mhf_age_s:
            return self._last_mhf_angle - angle  # NaN when no MHF since the previous HS
        return np.nan

    def _detect_thr_entries(self, first: bool, angle: float) -> tuple[bool, bool]:
        """Step both THR hysteresis states; (entered from below, entered from above)."""
        h = self._cfg.thr_hysteresis_deg
        up_before, down_before = self._thr_up_state, self._thr_down_state
        if first:
            self._thr_up_state = angle >= self._low
            self._thr_down_state = not angle >= self._high + h
            return False, False
        if angle >= self._low:
            self._thr_up_state = True
        elif angle <= self._low - h:
            self._thr_up_state = False
        if angle >= self._high + h:
            self._thr_down_state = False
        elif angle <= self._high:
            self._thr_down_state = True
        return self._thr_up_state and not up_before, self._thr_down_state and not down_before
