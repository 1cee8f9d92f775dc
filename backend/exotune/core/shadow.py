"""Shadow replay: a candidate's FSM mode per sample of a trial that arrives in chunks.

The server proves a candidate threshold set live while the device runs its approved set
(issue 19): each stored chunk is replayed through the detectors and the FSM with the
candidate. This is the offline pipeline, not a second detector: every chunk runs
:func:`~exotune.core.events.detect_events` over a *window* — a carried tail of recent
samples plus the new chunk — then :func:`~exotune.core.events.swing_confirmed` and
:func:`~exotune.core.fsm.replay` over the window's events in the new chunk, from the FSM
state carried from the previous chunk. Fed a whole trial in any chunking, the modes are
those of ``replay(detect_events(trial))`` with the same GRF reference (tests/unit/
test_shadow.py checks it on both simulator profiles, the real recording and a prosthesis
log, for chunks of one sample to several seconds).

The GRF reference
-----------------
Offline, the heel-strike detector's reference is a percentile of the *whole* trial's GRF,
which a live replay cannot know. The replay uses ``thresholds.detector.grf_reference``
when the set fixes one; else it calibrates it once from the trial's first
``calibration_s`` seconds (the same percentile, :func:`calibrated_reference`) and freezes
it. Until then no sample has a mode: the first chunks' modes come together once the
trial is ``calibration_s`` long. An offline comparison that should agree with the live
band uses the same frozen reference (:func:`with_reference`).

Where the window starts, and why the result is the offline one
--------------------------------------------------------------
The detectors carry state from sample to sample: two causal low-pass filters, three
hysteresis comparators, the refractory periods of HS and MHF, the MHF's arming, and the
pairing of a heel strike with its swing's MHF. A window start ``S`` gives the offline
events from the window's end of tail on when all of them start there as offline has them:

- ``S + 1`` is a heel strike the replay detected (the sample before it, ``S``, is
  unloaded, as the window's comparator assumes of a first sample below the HS level): the
  HS comparator, its refractory period and the heel strike / MHF pairing are in step from
  that heel strike on;
- θ at ``S`` sets both THR comparators (at or above ``low``, or at or below ``low − h``;
  at or above ``high + h``, or at or below ``high``), so the window's first-sample state
  is the offline one;
- the MHF detector cannot tell the window from offline: θ̇ stayed below
  ``mhf_arm_velocity_deg_s`` from the last MHF to ``S`` (offline is not armed, as the
  window's fresh detector), and θ̇ stays below 90 % of it after ``S`` for ``_SETTLE_S``
  (the window's filters, started at rest, settle) and until that MHF's refractory period
  is over (no MHF the window would take and offline refuse can be armed before);
- at least ``tail_s`` (3 s) of samples lie between ``S`` and the new chunk: the slowest
  filter (6 Hz, 2nd-order Butterworth, time constant 37 ms) has then decayed by e⁻⁸⁰,
  far below a float64's resolution, so θ̇ and θ̈ in the chunk are the offline values.

The replay keeps the window from the newest such start (:meth:`ShadowReplay.feed`).
Without one for ``max_buffer_s`` (30 s: no detected heel strike, e.g. seated or standing
still for that long) the window starts at the newest sample that sets the three
comparators instead and :attr:`ShadowReplay.fallback_windows` counts it; from there the
modes may differ from offline (a refractory or arming state the window does not know)
until the next heel strike is a start again. None of the test trials needs one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt

from .events import EventKind, EventStream, detect_events, grf_reference_level, swing_confirmed
from .fsm import replay
from .signals import thigh_velocity
from .trial import Trial
from .types import MODE_CODES, DetectorConfig, Mode, ThresholdSet

FloatArray = npt.NDArray[np.float64]
ModeArray = npt.NDArray[np.int8]

#: After a window start, how long θ̇ must stay well below the arming velocity (s).
_SETTLE_S = 0.2


@dataclass(frozen=True, slots=True)
class ShadowConfig:
    """How much of the trial the replay keeps and how it calibrates the GRF reference.

    Attributes
    ----------
    tail_s
        Samples kept before each new chunk at least (see the module docstring).
    max_buffer_s
        Longest the replay keeps samples while it finds no window start.
    calibration_s
        The GRF reference is the detector's percentile of this first part of the trial;
        if that is not positive (no load yet), of twice as much, and so on.
    """

    tail_s: float = 3.0
    max_buffer_s: float = 30.0
    calibration_s: float = 5.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.tail_s) and self.tail_s > 0):
            raise ValueError("tail_s must be a positive number of seconds")
        if not self.max_buffer_s > self.tail_s:
            raise ValueError("max_buffer_s must exceed tail_s")
        if not (math.isfinite(self.calibration_s) and self.calibration_s > 0):
            raise ValueError("calibration_s must be a positive number of seconds")


def calibrated_reference(
    time_s: FloatArray, grf: FloatArray, detector: DetectorConfig, calibration_s: float
) -> float | None:
    """The GRF reference a shadow replay freezes, or None while the trial is too short.

    ``detector.grf_reference`` when set; else the detector's percentile of the GRF of the
    first ``k · calibration_s`` seconds, for the smallest ``k`` whose part of the trial has
    passed and gives a positive level. Only the samples decide, not how they were chunked.
    """
    if detector.grf_reference is not None:
        return float(detector.grf_reference)
    if not len(time_s):
        return None
    elapsed = time_s - time_s[0]
    k = 1
    while elapsed[-1] >= k * calibration_s:
        try:
            return grf_reference_level(grf[elapsed < k * calibration_s], detector)
        except ValueError:  # no load in that part yet: try a longer one
            k += 1
    return None


def with_reference(thresholds: ThresholdSet, grf_reference: float) -> ThresholdSet:
    """The set with its detector's GRF reference fixed (what the replay runs)."""
    return replace(thresholds, detector=replace(thresholds.detector, grf_reference=grf_reference))


def _sets_hysteresis(x: float, on: float, off: float) -> bool:
    """True when ``x`` sets a comparator of :func:`~exotune.core.signals.hysteresis_state`."""
    return x >= on or x <= off


class ShadowReplay:
    """One trial's candidate replay, fed chunk by chunk in sample order.

    Parameters
    ----------
    thresholds
        The candidate set.
    sample_rate_hz
        The trial's declared rate (what the offline pipeline reads from its metadata).
    config
        Window and calibration settings.
    initial
        The FSM's mode before the first sample.
    """

    def __init__(
        self,
        thresholds: ThresholdSet,
        sample_rate_hz: float,
        *,
        config: ShadowConfig | None = None,
        initial: Mode = Mode.WALK,
    ) -> None:
        self.config = config or ShadowConfig()
        self.sample_rate_hz = float(sample_rate_hz)
        self._thresholds = thresholds
        self._effective: ThresholdSet | None = None
        self._state = MODE_CODES[initial]
        self._start = 0  # global index of the buffer's first sample (the window start)
        self._decided = 0  # samples whose mode was returned
        self._time = np.zeros(0)
        self._angle = np.zeros(0)
        self._grf = np.zeros(0)
        self._velocity = np.zeros(0)  # NaN where the device sent none
        self._hs: list[int] = []  # global indices of detected heel strikes, from _start on
        self._mhf: list[int] = []  # global indices of detected MHFs, from _start on
        # The offline MHF detector is as a fresh one at _start (the trial's start, or a
        # window start); False after a fallback start.
        self._fresh = True
        self.fallback_windows = 0
        self._calibrate()

    @classmethod
    def rebuild(
        cls,
        thresholds: ThresholdSet,
        sample_rate_hz: float,
        samples: dict[str, FloatArray],
        *,
        config: ShadowConfig | None = None,
    ) -> ShadowReplay:
        """The replay as it stands after a stored prefix of the trial (e.g. after a restart).

        ``samples`` holds ``time_s``, ``thigh_angle_deg``, ``grf`` and optionally
        ``thigh_velocity_deg_s``. Fed as one chunk, the prefix gives the state any
        chunking of it would (the replay's modes do not depend on the chunking).
        """
        out = cls(thresholds, sample_rate_hz, config=config)
        if len(samples["time_s"]):
            out.feed(
                samples["time_s"],
                samples["thigh_angle_deg"],
                samples["grf"],
                samples.get("thigh_velocity_deg_s"),
            )
        return out

    @property
    def thresholds(self) -> ThresholdSet | None:
        """The set as replayed (GRF reference fixed), None until calibrated."""
        return self._effective

    @property
    def grf_reference(self) -> float | None:
        """The frozen GRF reference, None until calibrated."""
        return None if self._effective is None else self._effective.detector.grf_reference

    @property
    def n_samples(self) -> int:
        """Samples fed so far."""
        return self._start + len(self._time)

    @property
    def n_decided(self) -> int:
        """Samples whose mode was returned (all fed ones once calibrated)."""
        return self._decided

    @property
    def mode(self) -> Mode:
        """The FSM's mode after the last decided sample."""
        return Mode.from_code(self._state)

    def feed(
        self,
        time_s: FloatArray,
        thigh_angle_deg: FloatArray,
        grf: FloatArray,
        thigh_velocity_deg_s: FloatArray | None = None,
    ) -> ModeArray:
        """Append the next samples; return the mode codes of the samples decided by them.

        Once calibrated, those are exactly the new samples; before, none, and at the
        calibration every sample so far.
        """
        n = len(time_s)
        velocity = (
            np.full(n, np.nan)
            if thigh_velocity_deg_s is None
            else np.asarray(thigh_velocity_deg_s, dtype=np.float64)
        )
        self._time = np.concatenate([self._time, np.asarray(time_s, dtype=np.float64)])
        self._angle = np.concatenate([self._angle, np.asarray(thigh_angle_deg, dtype=np.float64)])
        self._grf = np.concatenate([self._grf, np.asarray(grf, dtype=np.float64)])
        self._velocity = np.concatenate([self._velocity, velocity])
        if self._effective is None and not self._calibrate():
            return np.zeros(0, dtype=np.int8)
        return self._replay_window()

    def flush(self) -> ModeArray:
        """The trial ended before calibration: calibrate on what there is; decide the rest."""
        if self._effective is not None or not len(self._time):
            return np.zeros(0, dtype=np.int8)
        try:
            reference = grf_reference_level(self._grf, self._thresholds.detector)
        except ValueError:
            return np.zeros(0, dtype=np.int8)
        self._effective = with_reference(self._thresholds, reference)
        return self._replay_window()

    # ----- the window -------------------------------------------------------------------

    def _calibrate(self) -> bool:
        reference = calibrated_reference(
            self._time, self._grf, self._thresholds.detector, self.config.calibration_s
        )
        if reference is not None and self._effective is None:
            self._effective = with_reference(self._thresholds, reference)
        return self._effective is not None

    def _window_velocity(self) -> FloatArray | None:
        """The device's θ̇ when every sample of the window has it, else None (estimated)."""
        return self._velocity if np.isfinite(self._velocity).all() else None

    def _replay_window(self) -> ModeArray:
        """Detect over the buffer, replay its new part from the carried state; move the start."""
        thresholds = self._effective
        assert thresholds is not None
        window = Trial(
            time_s=self._time,
            thigh_angle_deg=self._angle,
            grf=self._grf,
            thigh_velocity_deg_s=self._window_velocity(),
            metadata={"sample_rate_hz": repr(self.sample_rate_hz)},
        )
        events = detect_events(window, thresholds.thr_band_deg, thresholds.detector)
        first_new = self._decided - self._start
        self._remember(events, first_new)
        modes = self._modes(swing_confirmed(events), first_new, thresholds)
        self._decided = self.n_samples
        self._move_start(window)
        return modes

    def _remember(self, events: EventStream, first_new: int) -> None:
        """Keep the heel strikes and the newest MHF of the new part (offline's, see above)."""
        new = events.index >= first_new
        hs = events.index[new & events.of_kind(EventKind.HS)]
        self._hs.extend(int(k) + self._start for k in hs.tolist())
        mhf = events.index[new & events.of_kind(EventKind.MHF)]
        self._mhf.extend(int(k) + self._start for k in mhf.tolist())

    def _modes(self, confirmed: EventStream, first_new: int, thresholds: ThresholdSet) -> ModeArray:
        """The FSM over the confirmed events of the new part, from the carried state.

        :func:`~exotune.core.fsm.replay` confirms swings again: a no-op on confirmed events
        (each kept MHF sits on its heel strike's sample, just before it).
        """
        new = confirmed.index >= first_new
        part = EventStream(
            index=confirmed.index[new] - first_new,
            time_s=confirmed.time_s[new],
            kind=confirmed.kind[new],
            value=confirmed.value[new],
            angle_deg=confirmed.angle_deg[new],
            n_samples=len(self._time) - first_new,
            grf_reference=confirmed.grf_reference,
        )
        timeline = replay(part, thresholds, initial=Mode.from_code(self._state))
        modes = timeline.mode_per_sample()
        if len(modes):
            self._state = int(modes[-1])
        return modes

    def _move_start(self, window: Trial) -> None:
        """Drop the samples before the newest window start at least ``tail_s`` back."""
        start = self._newest_start(window)
        fresh = True
        if start is None:
            if window.time_s[-1] - window.time_s[0] <= self.config.max_buffer_s:
                return
            start, fresh = self._fallback_start(window), False
            self.fallback_windows += 1
        cut = start - self._start
        if cut <= 0:
            return
        self._time, self._angle = self._time[cut:], self._angle[cut:]
        self._grf, self._velocity = self._grf[cut:], self._velocity[cut:]
        self._hs = [k for k in self._hs if k >= start]
        self._mhf = [k for k in self._mhf if k >= start]
        self._start, self._fresh = start, fresh

    def _newest_start(self, window: Trial) -> int | None:
        """The newest sample before a detected heel strike that is a window start."""
        latest_time = window.time_s[-1] - self.config.tail_s
        velocity: FloatArray | None = None
        for h in reversed(self._hs):
            s = h - 1 - self._start
            if s <= 0 or window.time_s[s] > latest_time:
                continue
            if velocity is None:
                velocity = self._velocity_of(window)
            if self._is_start(window, velocity, s):
                return s + self._start
        return None

    def _velocity_of(self, window: Trial) -> FloatArray:
        if window.thigh_velocity_deg_s is not None:
            return window.thigh_velocity_deg_s
        cutoff = self._thresholds.detector.velocity_cutoff_hz
        return thigh_velocity(window.thigh_angle_deg, self.sample_rate_hz, cutoff)

    def _is_start(self, window: Trial, velocity: FloatArray, s: int) -> bool:
        """True when window index ``s`` (before a heel strike) starts a window as offline."""
        thresholds = self._effective
        assert thresholds is not None
        cfg = thresholds.detector
        if not self._sets_thr(float(window.thigh_angle_deg[s]), thresholds):
            return False
        before = [k - self._start for k in self._mhf if k - self._start <= s]
        if before:
            m = before[-1]
            quiet_until = max(window.time_s[s] + _SETTLE_S, window.time_s[m] + cfg.mhf_refractory_s)
        else:  # no MHF since the buffer's start: fresh there, or unknown after a fallback
            m, quiet_until = -1, window.time_s[s] + _SETTLE_S
            if not self._fresh:
                return False
        quiet = window.time_s[s:] <= quiet_until
        if np.any(velocity[s:][quiet] >= 0.9 * cfg.mhf_arm_velocity_deg_s):
            return False  # the window could arm (and fire) where offline cannot
        return not np.any(velocity[m + 1 : s] >= cfg.mhf_arm_velocity_deg_s)

    def _sets_thr(self, angle: float, thresholds: ThresholdSet) -> bool:
        low, high = thresholds.thr_band_deg
        h = thresholds.detector.thr_hysteresis_deg
        return _sets_hysteresis(angle, low, low - h) and _sets_hysteresis(angle, high + h, high)

    def _fallback_start(self, window: Trial) -> int:
        """The newest sample ``tail_s`` back that sets the GRF and THR comparators."""
        thresholds = self._effective
        assert thresholds is not None
        cfg = thresholds.detector
        reference = float(cfg.grf_reference or 0.0)
        on, off = cfg.hs_threshold_fraction * reference, cfg.hs_release_fraction * reference
        latest_time = window.time_s[-1] - self.config.tail_s
        last = int(np.searchsorted(window.time_s, latest_time, side="right")) - 1
        for s in range(last, 0, -1):
            grf = float(window.grf[s])
            if _sets_hysteresis(grf, on, off) and self._sets_thr(
                float(window.thigh_angle_deg[s]), thresholds
            ):
                return s + self._start
        return max(last, 0) + self._start
