"""The four-state transition FSM (Cheng et al. 2021, star topology; ARCHITECTURE 2.2).

=============  ==========  ======================================
state          event       switch when
=============  ==========  ======================================
walk           MHF         ICF-1 > th[W-SA]  → stair_ascent
walk           HS          ICF-2 > th[W-SD]  → stair_descent
walk           THR_UP      ICF-3 > th[W-S]   → sit
stair_ascent   MHF         ICF-1 < th[SA-W]  → walk
stair_descent  HS          ICF-2 < th[SD-W]  → walk
sit            THR_DOWN    ICF-3 < th[S-W]   → walk
=============  ==========  ======================================

Every other (state, event) pair leaves the state unchanged. A NaN ICF (an HS
with no MHF of its own swing, ``events``) never switches. **(exotune)** An MHF is
judged when the heel strike that ends its swing pairs with it, on that heel strike's
sample and before it (``events.swing_confirmed``); an MHF no heel strike pairs with
(a seated thigh peak) is never judged. The same table serves the
offline replay over an event stream (:func:`replay`) and the online
sample-by-sample recognizer (:class:`OnlineRecognizer`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .events import EventKind, EventStream, OnlineDetector, swing_confirmed
from .types import MODE_CODES, Mode, ThresholdSet, Transition

ModeArray = npt.NDArray[np.int8]

_WALK, _SIT, _SA, _SD = (
    MODE_CODES[m] for m in (Mode.WALK, Mode.SIT, Mode.STAIR_ASCENT, Mode.STAIR_DESCENT)
)
_MHF, _HS, _UP, _DOWN = (int(k) for k in EventKind)


def transition_rule(
    thresholds: ThresholdSet,
) -> dict[tuple[int, int], tuple[float, bool, int]]:
    """Return the FSM table ``(state code, event kind) → (threshold, fires_above, next state)``."""
    th = thresholds
    return {
        (_WALK, _MHF): (th[Transition.W_SA], True, _SA),
        (_WALK, _HS): (th[Transition.W_SD], True, _SD),
        (_WALK, _UP): (th[Transition.W_S], True, _SIT),
        (_SA, _MHF): (th[Transition.SA_W], False, _WALK),
        (_SD, _HS): (th[Transition.SD_W], False, _WALK),
        (_SIT, _DOWN): (th[Transition.S_W], False, _WALK),
    }


def next_state(
    table: dict[tuple[int, int], tuple[float, bool, int]], state: int, kind: int, value: float
) -> int:
    """Apply one event to a state code; return the new state code."""
    rule = table.get((state, kind))
    if rule is None:
        return state
    threshold, above, target = rule
    if (value > threshold) if above else (value < threshold):
        return target
    return state


@dataclass(frozen=True, eq=False)
class Timeline:
    """FSM output of one trial as switches.

    ``switch_index[i]`` is the first sample in mode ``modes[i + 1]``;
    ``modes[0]`` holds from sample 0.
    """

    switch_index: npt.NDArray[np.int64]
    modes: ModeArray
    n_samples: int

    def mode_per_sample(self) -> ModeArray:
        """Expand to one mode code per sample."""
        bounds = np.concatenate(([0], self.switch_index, [self.n_samples]))
        return np.repeat(self.modes, np.diff(bounds)).astype(np.int8)

    def switches(self) -> list[tuple[int, Mode, Mode]]:
        """List ``(sample index, from, to)`` of every switch."""
        return [
            (int(k), Mode.from_code(int(a)), Mode.from_code(int(b)))
            for k, a, b in zip(self.switch_index, self.modes[:-1], self.modes[1:], strict=True)
        ]


def replay(events: EventStream, thresholds: ThresholdSet, *, initial: Mode = Mode.WALK) -> Timeline:
    """Run the FSM over an event stream and return its mode timeline.

    The FSM sees each swing's MHF at the heel strike that ends it (:func:`swing_confirmed`).
    """
    events = swing_confirmed(events)
    table = transition_rule(thresholds)
    state = MODE_CODES[initial]
    switch_index: list[int] = []
    modes = [state]
    for idx, kind, value in zip(
        events.index.tolist(), events.kind.tolist(), events.value.tolist(), strict=True
    ):
        new = next_state(table, state, kind, value)
        if new != state:
            state = new
            if switch_index and switch_index[-1] == idx:
                # Two switches on one sample: the later one is what the sample shows.
                switch_index.pop()
                modes.pop()
                if modes[-1] == state:
                    continue
            switch_index.append(idx)
            modes.append(state)
    return Timeline(
        switch_index=np.asarray(switch_index, dtype=np.int64),
        modes=np.asarray(modes, dtype=np.int8),
        n_samples=events.n_samples,
    )


class OnlineRecognizer:
    """Detectors and FSM one sample at a time, as the device runs them.

    ``step`` returns the mode after the sample; feeding a whole trial gives the
    same per-sample modes as ``replay(detect_events(...))`` with the same
    ``grf_reference``.
    """

    def __init__(
        self, thresholds: ThresholdSet, sample_rate_hz: float, *, initial: Mode = Mode.WALK
    ) -> None:
        self.thresholds = thresholds
        self._detector = OnlineDetector(
            thresholds.thr_band_deg, thresholds.detector, sample_rate_hz
        )
        self._table = transition_rule(thresholds)
        self._state = MODE_CODES[initial]
        self._pending_mhf = math.nan  # ICF-1 of this swing's MHF, until its heel strike

    @property
    def mode(self) -> Mode:
        """Current mode."""
        return Mode.from_code(self._state)

    @property
    def detector(self) -> OnlineDetector:
        """The event detectors (read their state; feeding them directly would desync the FSM)."""
        return self._detector

    @property
    def safe_to_switch(self) -> bool:
        """True at a moment where new thresholds (or detectors) cannot split a step.

        - walk: the foot is loaded (stance, from a heel strike on) and θ is below the THR
          band. The next event that can switch the FSM is then the next swing's heel strike
          (with that swing's MHF, judged there) or a THR entry from below; each is judged
          wholly by the thresholds in force when it happens, and a new detector started
          here misses no half of one (with ``mhf_requires_swing`` no MHF happens in stance,
          and the heel strike that began it consumed the last swing's MHF).
        - sit: θ is above the THR band (seated, not standing up).
        - stair ascent or descent: never; the FSM first has to return to walk.
        - before the first sample: always (nothing is under way).

        Notes
        -----
        The paper's FSM has no pending-candidate state: a transition fires on one event.
        "Not mid-transition" therefore means "not between the events of one step", which
        is what stance-in-walk and seated-in-sit guarantee.
        """
        detector = self._detector
        if detector.samples_seen == 0:
            return True
        if self._state == _WALK:
            return detector.stance and detector.below_thr_band
        if self._state == _SIT:
            return detector.above_thr_band
        return False

    def set_thresholds(self, thresholds: ThresholdSet) -> None:
        """Use new thresholds from the next event on (detectors keep their state)."""
        if thresholds.thr_band_deg != self.thresholds.thr_band_deg or (
            thresholds.detector != self.thresholds.detector
        ):
            raise ValueError(
                "a new threshold set with other detector settings needs a new recognizer"
            )
        self.thresholds = thresholds
        self._table = transition_rule(thresholds)

    def step(
        self,
        time_s: float,
        thigh_angle_deg: float,
        grf: float,
        thigh_velocity_deg_s: float | None = None,
    ) -> Mode:
        """Consume one sample and return the mode the FSM is in after it."""
        for kind, value in self._detector.update(
            time_s, thigh_angle_deg, grf, thigh_velocity_deg_s
        ):
            if kind is EventKind.MHF:  # judged at its heel strike (swing_confirmed)
                self._pending_mhf = value
                continue
            if kind is EventKind.HS:
                mhf, self._pending_mhf = self._pending_mhf, math.nan
                if math.isfinite(value) and math.isfinite(mhf):
                    self._state = next_state(self._table, self._state, _MHF, mhf)
            self._state = next_state(self._table, self._state, int(kind), value)
        return Mode.from_code(self._state)
