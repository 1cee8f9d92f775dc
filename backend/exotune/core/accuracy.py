"""Recognition accuracy of transitions (paper eq. 10, ARCHITECTURE 2.3).

A ground-truth transition ``a → b`` at ``t_gt`` is detected correctly when the
FSM switches ``a → b`` within ``[t_gt − early_s, t_gt + window_s]``. The window
is one gait cycle of the instrumented leg — the paper's "within a one-step
delay" — measured per trial as the median heel-strike interval. Each FSM
switch can count for one ground-truth transition only; switches that match no
ground-truth transition are reported as false switches.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np

from .events import EventKind, EventStream
from .fsm import Timeline
from .trial import Trial, gt_transitions
from .types import TRANSITIONS, Mode, Transition

FALLBACK_WINDOW_S = 1.2


@dataclass(frozen=True, slots=True)
class AccuracyConfig:
    """Matching window around each ground-truth transition.

    ``window_s`` None means one gait cycle: the trial's median HS–HS interval,
    or ``FALLBACK_WINDOW_S`` when the trial has fewer than two heel strikes.
    """

    early_s: float = 1.0
    window_s: float | None = None


@dataclass(frozen=True, slots=True)
class Detection:
    """Outcome for one ground-truth transition."""

    transition: Transition
    gt_time_s: float
    detected: bool
    detected_time_s: float | None
    delay_s: float | None


@dataclass(frozen=True, slots=True)
class FalseSwitch:
    """An FSM switch that matches no ground-truth transition."""

    time_s: float
    source: Mode
    target: Mode


@dataclass(frozen=True, slots=True)
class Counts:
    """Correct and total ground-truth transitions."""

    correct: int = 0
    total: int = 0

    @property
    def accuracy(self) -> float:
        """Percent correct; NaN when there is nothing to count."""
        return 100.0 * self.correct / self.total if self.total else math.nan

    def __add__(self, other: Counts) -> Counts:
        return Counts(self.correct + other.correct, self.total + other.total)


@dataclass(frozen=True)
class TrialAccuracy:
    """Per-transition outcome of one trial."""

    name: str
    window_s: float
    detections: tuple[Detection, ...]
    false_switches: tuple[FalseSwitch, ...]

    def counts(self) -> dict[Transition, Counts]:
        """Correct/total per transition type (all six, zeros included)."""
        out = dict.fromkeys(TRANSITIONS, Counts())
        for d in self.detections:
            out[d.transition] = out[d.transition] + Counts(int(d.detected), 1)
        return out


@dataclass(frozen=True)
class AccuracyReport:
    """Accuracy pooled over trials."""

    trials: tuple[TrialAccuracy, ...] = field(default_factory=tuple)

    def counts(self) -> dict[Transition, Counts]:
        """Correct/total per transition, summed over trials."""
        out = dict.fromkeys(TRANSITIONS, Counts())
        for trial in self.trials:
            for t, c in trial.counts().items():
                out[t] = out[t] + c
        return out

    def overall(self) -> Counts:
        """All transitions of all trials together."""
        total = Counts()
        for c in self.counts().values():
            total = total + c
        return total


def gait_cycle_s(events: EventStream) -> float:
    """Median interval between heel strikes, or the fallback when there are too few."""
    hs = events.times(EventKind.HS)
    if len(hs) < 2:
        return FALLBACK_WINDOW_S
    return float(np.median(np.diff(hs)))


def match_transitions(
    trial: Trial,
    events: EventStream,
    timeline: Timeline,
    config: AccuracyConfig | None = None,
) -> TrialAccuracy:
    """Match the FSM switches of one trial against its ground-truth transitions."""
    cfg = config or AccuracyConfig()
    if trial.mode is None:
        raise ValueError(f"{trial.name or 'trial'}: no ground truth to evaluate against")
    window = cfg.window_s if cfg.window_s is not None else gait_cycle_s(events)
    time_s = trial.time_s
    switches = [(float(time_s[k]), a, b) for k, a, b in timeline.switches()]
    used = [False] * len(switches)
    detections: list[Detection] = []
    for gt in gt_transitions(trial.mode, time_s):
        src, dst = gt.transition.source, gt.transition.target
        match = None
        for i, (t_sw, a, b) in enumerate(switches):
            if used[i] or a is not src or b is not dst:
                continue
            if gt.time_s - cfg.early_s <= t_sw <= gt.time_s + window:
                match = i
                break
        if match is None:
            detections.append(Detection(gt.transition, gt.time_s, False, None, None))
        else:
            used[match] = True
            t_sw = switches[match][0]
            detections.append(Detection(gt.transition, gt.time_s, True, t_sw, t_sw - gt.time_s))
    false_switches = tuple(
        FalseSwitch(t, a, b) for (t, a, b), u in zip(switches, used, strict=True) if not u
    )
    return TrialAccuracy(trial.name, window, tuple(detections), false_switches)


def pool(trials: Iterable[TrialAccuracy]) -> AccuracyReport:
    """Pool per-trial outcomes into one report."""
    return AccuracyReport(tuple(trials))


def report_dict(report: AccuracyReport, *, with_trials: bool = True) -> dict[str, object]:
    """Return the JSON shape of ``exotune evaluate --json`` (docs/cli.md)."""

    def counts_dict(c: Counts) -> dict[str, object]:
        acc = c.accuracy
        return {
            "correct": c.correct,
            "total": c.total,
            "accuracy": None if math.isnan(acc) else acc,
        }

    out: dict[str, object] = {
        "transitions": {t.value: counts_dict(c) for t, c in report.counts().items()},
        "overall": counts_dict(report.overall()),
    }
    if with_trials:
        out["trials"] = [_trial_dict(t) for t in report.trials]
    return out


def _trial_dict(trial: TrialAccuracy) -> dict[str, object]:
    return {
        "name": trial.name,
        "window_s": trial.window_s,
        "detections": [
            {
                "transition": d.transition.value,
                "gt_time_s": d.gt_time_s,
                "detected": d.detected,
                "detected_time_s": d.detected_time_s,
                "delay_s": d.delay_s,
            }
            for d in trial.detections
        ],
        "false_switches": [
            {"time_s": f.time_s, "from": f.source.value, "to": f.target.value}
            for f in trial.false_switches
        ],
    }
