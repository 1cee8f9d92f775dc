"""Why the FSM switched, or did not: each decision it took, and one line per missed or false switch.

A *decision* is an event the FSM judged: an event for which the FSM table
(:func:`~exotune.core.fsm.transition_rule`) has a rule in the state the FSM was in. It
records the state, the rule's transition and threshold, the event's ICF value, whether
the rule fired, and the events that fed the ICF. The FSM sees the events as
:func:`~exotune.core.events.swing_confirmed` gives them (an MHF at the heel strike that
ends its swing) and steps with :func:`~exotune.core.fsm.next_state`, as
:func:`~exotune.core.fsm.replay` does; the fired decisions are therefore its switches
(:func:`switches`, tested against ``replay``).

A *finding* explains one outcome of the accuracy matching
(:func:`~exotune.core.accuracy.match_transitions`, so "missed" and "false switch" mean
what they mean in every accuracy figure): a labelled transition detected, missed or
detected late, or a false switch, each with the decision(s) nearest to it. "Late" is a
missed transition whose switch came after the matching window but before the next
labelled transition; that switch is a false switch to the accuracy and is explained
here as the late detection, not twice.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from .accuracy import AccuracyConfig, Detection, FalseSwitch, TrialAccuracy, match_transitions
from .events import EventKind, EventStream, swing_confirmed
from .fsm import Timeline, next_state, replay, transition_rule
from .trial import Trial
from .types import ICF, ICF_OF, MODE_CODES, UNLABELLED, Mode, ThresholdSet, Transition

_EVENT_NAMES = {
    EventKind.MHF: "MHF",
    EventKind.HS: "HS",
    EventKind.THR_UP: "THR_UP",
    EventKind.THR_DOWN: "THR_DOWN",
}


def mode_name(mode: Mode) -> str:
    """A mode as a clinician reads it: ``stair ascent``."""
    return mode.value.replace("_", " ")


def _unit(icf: ICF) -> str:
    return "°/s" if icf is ICF.THR_VELOCITY else "°"


@dataclass(frozen=True, slots=True)
class EventRef:
    """One detected event that fed a decision (time in the trial's time base)."""

    kind: EventKind
    time_s: float
    angle_deg: float


@dataclass(frozen=True, slots=True)
class Decision:
    """One event the FSM judged.

    ``index`` and ``time_s`` are the sample the FSM judged it on (an MHF: the heel strike
    that ends its swing); ``inputs`` are the events its ICF comes from: ICF-1 the MHF and
    the heel strike that confirmed it, ICF-2 the MHF of the swing and the heel strike (the
    heel strike alone when ICF-2 is NaN), ICF-3 the THR entry.
    """

    index: int
    time_s: float
    state: Mode
    kind: EventKind
    transition: Transition
    value: float
    threshold: float
    fires_above: bool
    fired: bool
    inputs: tuple[EventRef, ...]

    @property
    def icf(self) -> ICF:
        """The feature the rule compares."""
        return ICF_OF[self.transition]

    @property
    def event_time_s(self) -> float:
        """When the deciding event happened (an MHF's peak, not the heel strike judging it)."""
        return next(e.time_s for e in self.inputs if e.kind is self.kind)

    def comparison(self) -> str:
        """``ICF-1 = 47.9° < W-SA 50.52°`` (the relation the values have, whatever the rule)."""
        unit = _unit(self.icf)
        head = f"{self.icf.value} = "
        if math.isnan(self.value):
            return f"{head}n/a (no MHF of this swing) for {self.transition.value}"
        sign = "<" if self.value < self.threshold else ">" if self.value > self.threshold else "="
        return (
            f"{head}{self.value:.1f}{unit} {sign} {self.transition.value} "
            f"{self.threshold:.2f}{unit}"
        )

    def text(self, origin_s: float = 0.0) -> str:
        """The decision in one line, times counted from ``origin_s``."""
        at = self.event_time_s - origin_s
        where = f"at {_EVENT_NAMES[self.kind]} {at:.2f} s"
        if self.kind is EventKind.MHF:
            where += f" (judged at HS {self.time_s - origin_s:.2f} s)"
        elif self.kind is EventKind.HS and len(self.inputs) > 1:
            where += f" (MHF {self.inputs[0].time_s - origin_s:.2f} s)"
        return f"{self.comparison()} {where}"


def _swing_pairs(events: EventStream) -> dict[int, tuple[EventRef, EventRef]]:
    """Heel strike sample → (the MHF of its swing, the heel strike), as ``swing_confirmed`` pairs.

    The MHF of a heel strike's swing is the last MHF since the previous heel strike, when the
    heel strike's ICF-2 is finite (``events._icf2``, ``events.swing_confirmed``).
    """
    pairs: dict[int, tuple[EventRef, EventRef]] = {}
    last: EventRef | None = None
    for idx, t, kind, value, angle in zip(
        events.index.tolist(),
        events.time_s.tolist(),
        events.kind.tolist(),
        events.value.tolist(),
        events.angle_deg.tolist(),
        strict=True,
    ):
        if kind == EventKind.MHF:
            last = EventRef(EventKind.MHF, t, angle)
        elif kind == EventKind.HS:
            if last is not None and math.isfinite(value):
                pairs[idx] = (last, EventRef(EventKind.HS, t, angle))
            last = None
    return pairs


def decisions(
    events: EventStream, thresholds: ThresholdSet, *, initial: Mode = Mode.WALK
) -> tuple[Decision, ...]:
    """Every event the FSM judges over ``events`` with ``thresholds``, in order.

    The same events (``swing_confirmed``), table (``transition_rule``) and step
    (``next_state``) as :func:`~exotune.core.fsm.replay`; events with no rule in the
    current state are not decisions.
    """
    judged = swing_confirmed(events)
    pairs = _swing_pairs(events)
    table = transition_rule(thresholds)
    state = MODE_CODES[initial]
    out: list[Decision] = []
    for idx, t, kind, value, angle in zip(
        judged.index.tolist(),
        judged.time_s.tolist(),
        judged.kind.tolist(),
        judged.value.tolist(),
        judged.angle_deg.tolist(),
        strict=True,
    ):
        rule = table.get((state, kind))
        if rule is None:
            continue
        threshold, above, target = rule
        new = next_state(table, state, kind, value)
        source = Mode.from_code(state)
        transition = Transition.between(source, Mode.from_code(target))
        assert transition is not None  # every rule is an edge of the star
        event = EventKind(kind)
        inputs: tuple[EventRef, ...] = (EventRef(event, t, angle),)
        if event in (EventKind.MHF, EventKind.HS) and idx in pairs:
            inputs = pairs[idx]
        fired = new != state
        out.append(
            Decision(idx, t, source, event, transition, value, threshold, above, fired, inputs)
        )
        state = new
    return tuple(out)


def switches(found: tuple[Decision, ...] | list[Decision]) -> list[tuple[int, Mode, Mode]]:
    """The FSM's switches ``(sample, from, to)`` from its fired decisions, as ``Timeline.switches``.

    Two switches on one sample show as the later state (``replay``): a round trip on one
    sample is no switch.
    """
    out: list[tuple[int, Mode, Mode]] = []
    for d in found:
        if not d.fired:
            continue
        target = d.transition.target
        if out and out[-1][0] == d.index:
            first = out.pop()
            if first[1] is not target:
                out.append((d.index, first[1], target))
            continue
        out.append((d.index, d.state, target))
    return out


#: A stay of the FSM in one mode: ``(mode, from s, to s)``.
Stay = tuple[Mode, float, float]


class Outcome(StrEnum):
    """What happened to a labelled transition, or a switch no label explains."""

    DETECTED = "detected"
    MISSED = "missed"
    LATE = "late"
    FALSE_SWITCH = "false_switch"


@dataclass(frozen=True, slots=True)
class Finding:
    """One outcome of the accuracy matching with the decisions that explain it.

    ``time_s`` is the label's time (the switch's for a false switch); ``window_s`` the
    matching window searched; ``decisions`` the nearest relevant ones (for a missed
    transition: the judged event of its type in the window closest to firing); ``judged``
    how many of its type were judged in the window; ``fsm_elsewhere`` the FSM's stays in
    another mode than the transition's source that overlap the window, as ``(mode, from s,
    to s)`` (no rule of the transition is judged there); ``labelled_mode`` the label at a
    false switch; ``unjudged_mhf_s`` MHFs in the window no heel strike confirmed (never
    judged, in any mode).
    """

    outcome: Outcome
    transition: Transition | None
    source: Mode
    target: Mode
    time_s: float
    window_s: tuple[float, float]
    switch_time_s: float | None = None
    decisions: tuple[Decision, ...] = ()
    judged: int = 0
    fsm_elsewhere: tuple[Stay, ...] = ()
    labelled_mode: Mode | None = None
    unjudged_mhf_s: tuple[float, ...] = ()

    def text(self, origin_s: float = 0.0) -> str:
        """The explanation in one line, times counted from ``origin_s``."""
        return _finding_text(self, origin_s)


@dataclass(frozen=True, slots=True)
class Explanation:
    """The decisions of one replay and the findings of its accuracy matching (if labelled)."""

    decisions: tuple[Decision, ...]
    findings: tuple[Finding, ...]
    accuracy: TrialAccuracy | None


def explain(
    trial: Trial,
    events: EventStream,
    thresholds: ThresholdSet,
    timeline: Timeline | None = None,
    *,
    config: AccuracyConfig | None = None,
    initial: Mode = Mode.WALK,
) -> Explanation:
    """Decisions of the FSM over a trial and, when it is labelled, a finding per outcome.

    ``timeline`` is the replay of ``events`` with ``thresholds`` (computed when None); a
    timeline whose switches the decisions do not reproduce is a ValueError.
    """
    found = decisions(events, thresholds, initial=initial)
    timeline = replay(events, thresholds, initial=initial) if timeline is None else timeline
    if switches(found) != timeline.switches():
        raise ValueError("the timeline is not the replay of these events with these thresholds")
    if not trial.is_labelled:
        return Explanation(found, (), None)
    accuracy = match_transitions(trial, events, timeline, config)
    early = (config or AccuracyConfig()).early_s
    context = _Context(trial, events, timeline, found, early, accuracy.window_s)
    return Explanation(found, context.findings(accuracy), accuracy)


class _Context:
    """What the findings of one trial are looked up in (decisions by time and by sample)."""

    def __init__(
        self,
        trial: Trial,
        events: EventStream,
        timeline: Timeline,
        found: tuple[Decision, ...],
        early_s: float,
        late_s: float,
    ) -> None:
        self.trial, self.events, self.timeline, self.found = trial, events, timeline, found
        self.early_s, self.late_s = early_s, late_s
        # decisions are in sample order: a window of them is a slice
        self._times = np.asarray([d.time_s for d in found], dtype=np.float64)
        self._pairs = _swing_pairs(events)
        self._fired: dict[int, list[Decision]] = {}
        for d in found:
            if d.fired:
                self._fired.setdefault(d.index, []).append(d)

    def _between(self, lo: float, hi: float) -> tuple[Decision, ...]:
        a = np.searchsorted(self._times, lo, side="left")
        b = np.searchsorted(self._times, hi, side="right")
        return self.found[int(a) : int(b)]

    def findings(self, accuracy: TrialAccuracy) -> tuple[Finding, ...]:
        false = list(accuracy.false_switches)
        gt_times = [d.gt_time_s for d in accuracy.detections]
        out: list[Finding] = []
        for k, d in enumerate(accuracy.detections):
            if d.detected:
                out.append(self._detected(d))
                continue
            until = gt_times[k + 1] if k + 1 < len(gt_times) else math.inf
            late = next(
                (
                    f
                    for f in false
                    if f.source is d.transition.source
                    and f.target is d.transition.target
                    and d.gt_time_s + self.late_s < f.time_s < until
                ),
                None,
            )
            if late is not None:
                false.remove(late)
            out.append(self._missed(d, late))
        out.extend(self._false(f) for f in false)
        return tuple(sorted(out, key=lambda f: f.time_s))

    def _window(self, t: float) -> tuple[float, float]:
        return (t - self.early_s, t + self.late_s)

    def _fired_at(self, time_s: float, target: Mode) -> tuple[Decision, ...]:
        """The decision that switched to ``target`` on the sample of ``time_s`` (a switch's)."""
        k = int(np.searchsorted(self.trial.time_s, time_s))
        fired = self._fired.get(k, [])
        hit = [d for d in fired if d.transition.target is target]
        return tuple(hit[-1:] or fired[-1:])

    def _detected(self, d: Detection) -> Finding:
        t = d.transition
        assert d.detected_time_s is not None
        return Finding(
            Outcome.DETECTED,
            t,
            t.source,
            t.target,
            d.gt_time_s,
            self._window(d.gt_time_s),
            switch_time_s=d.detected_time_s,
            decisions=self._fired_at(d.detected_time_s, t.target),
        )

    def _missed(self, d: Detection, late: FalseSwitch | None) -> Finding:
        t = d.transition
        lo, hi = self._window(d.gt_time_s)
        judged = [x for x in self._between(lo, hi) if x.transition is t]
        shown: tuple[Decision, ...] = (_closest_to_firing(judged),) if judged else ()
        if late is not None:
            shown = (*shown, *self._fired_at(late.time_s, t.target))
        return Finding(
            Outcome.LATE if late is not None else Outcome.MISSED,
            t,
            t.source,
            t.target,
            d.gt_time_s,
            (lo, hi),
            switch_time_s=None if late is None else late.time_s,
            decisions=shown,
            judged=len(judged),
            fsm_elsewhere=self._elsewhere(t.source, lo, hi),
            unjudged_mhf_s=self._unjudged_mhf(lo, hi) if ICF_OF[t] is ICF.MHF_ANGLE else (),
        )

    def _false(self, f: FalseSwitch) -> Finding:
        k = int(np.searchsorted(self.trial.time_s, f.time_s))
        assert self.trial.mode is not None
        label = int(self.trial.mode[min(k, len(self.trial) - 1)])
        return Finding(
            Outcome.FALSE_SWITCH,
            Transition.between(f.source, f.target),
            f.source,
            f.target,
            f.time_s,
            (f.time_s, f.time_s),
            switch_time_s=f.time_s,
            decisions=self._fired_at(f.time_s, f.target),
            labelled_mode=None if label == UNLABELLED else Mode.from_code(label),
        )

    def _elsewhere(self, source: Mode, lo: float, hi: float) -> tuple[Stay, ...]:
        """The FSM's stays in other modes than ``source`` overlapping ``[lo, hi]``."""
        tl, time = self.timeline, self.trial.time_s
        starts = [float(time[0]), *(float(time[k]) for k in tl.switch_index)]
        ends = [*starts[1:], float(time[-1])]
        return tuple(
            (Mode.from_code(int(code)), a, b)
            for code, a, b in zip(tl.modes.tolist(), starts, ends, strict=True)
            if code != source.code and a <= hi and b >= lo
        )

    def _unjudged_mhf(self, lo: float, hi: float) -> tuple[float, ...]:
        """MHFs in ``[lo, hi]`` that no heel strike confirmed (the FSM never saw them)."""
        confirmed = {mhf.time_s for mhf, _ in self._pairs.values()}
        mhf = self.events.times(EventKind.MHF)
        return tuple(float(t) for t in mhf if lo <= t <= hi and float(t) not in confirmed)


def _closest_to_firing(judged: list[Decision]) -> Decision:
    """The decision whose value came closest to crossing its threshold (NaN: farthest)."""

    def shortfall(d: Decision) -> float:
        if math.isnan(d.value):
            return math.inf
        return d.threshold - d.value if d.fires_above else d.value - d.threshold

    return min(judged, key=shortfall)


_EVENT_OF_ICF = {ICF.MHF_ANGLE: "MHF", ICF.MHF_MINUS_HS: "HS", ICF.THR_VELOCITY: "THR entry"}


def _finding_text(f: Finding, origin: float) -> str:
    change = f"{mode_name(f.source)} → {mode_name(f.target)}"
    at = f.time_s - origin
    lo, hi = (w - origin for w in f.window_s)
    said = [d.text(origin) for d in f.decisions]
    if f.outcome is Outcome.DETECTED:
        assert f.switch_time_s is not None
        delay = f.switch_time_s - f.time_s
        head = f"{change} labelled at {at:.2f} s, detected at {f.switch_time_s - origin:.2f} s "
        return head + f"({delay:+.2f} s)" + (f": {said[0]}" if said else "")
    if f.outcome is Outcome.FALSE_SWITCH:
        label = "" if f.labelled_mode is None else f" (labelled {mode_name(f.labelled_mode)})"
        return f"false switch {change} at {at:.2f} s{label}" + (f": {said[0]}" if said else "")
    assert f.transition is not None
    event = _EVENT_OF_ICF[ICF_OF[f.transition]]
    head = f"{'late' if f.outcome is Outcome.LATE else 'missed'} {change} at {at:.2f} s"
    if f.outcome is Outcome.LATE:
        assert f.switch_time_s is not None
        delay = f.switch_time_s - f.time_s
        head += (
            f": switched only at {f.switch_time_s - origin:.2f} s ({delay:+.2f} s, "
            f"window {f.window_s[1] - f.time_s:+.2f} s)" + (f" on {said[-1]}" if said else "")
        )
        said = said[:-1]
        if not said:
            return head + ";" + _why_none(f, event, origin)
        return head + f"; in the window {said[0]}" + _of_judged(f, event)
    if said:
        return head + f": {said[0]}" + _of_judged(f, event, lo, hi)
    return head + ":" + _why_none(f, event, origin)


def _of_judged(f: Finding, event: str, lo: float | None = None, hi: float | None = None) -> str:
    if f.judged < 2:
        return ""
    span = "" if lo is None or hi is None else f" {lo:.2f}–{hi:.2f} s"
    return f" (the closest of {f.judged} {event}s judged in the window{span})"


def _why_none(f: Finding, event: str, origin: float) -> str:
    """Why no event of the transition's type was judged in the window."""
    assert f.transition is not None
    lo, hi = (w - origin for w in f.window_s)
    span = f"{lo:.2f}–{hi:.2f} s"
    source = mode_name(f.source)
    whole = [(m, a) for m, a, b in f.fsm_elsewhere if a <= f.window_s[0] and b >= f.window_s[1]]
    if whole:
        mode, since = whole[0]
        return (
            f" the FSM was in {mode_name(mode)} (since {since - origin:.2f} s), not {source}, "
            f"so {f.transition.value} was not judged in {span}"
        )
    text = f" no {event} judged in {span}"
    if f.fsm_elsewhere:
        stays = ", ".join(
            f"{mode_name(m)} {a - origin:.2f}–{b - origin:.2f} s" for m, a, b in f.fsm_elsewhere
        )
        text += f"; the FSM was in {stays}, not {source}"
    if f.unjudged_mhf_s:
        text += (
            f"; the MHF at {f.unjudged_mhf_s[0] - origin:.2f} s had no heel strike ending its swing"
        )
    return text
