"""Recognition accuracy (paper eq. 10) and what the user feels (ARCHITECTURE 2.3, 2.9).

A ground-truth transition ``a → b`` at ``t_gt`` is detected correctly when the
FSM switches ``a → b`` within ``[t_gt − early_s, t_gt + window_s]``. The window
is one gait cycle of the instrumented leg — the paper's "within a one-step
delay" — measured per trial as the median heel-strike interval (``late_strides``
cycles; 1 by default). Each FSM switch can count for one ground-truth transition
only; switches that match no ground-truth transition are false switches.

Accuracy counts detections only, and is blind to what a user of the exoskeleton
feels most: the assistance changes whenever the FSM does. So every evaluation
also reports false switches (count, per minute of labelled time, by from → to),
the time spent in a wrong mode (seconds and percent of each labelled mode's
time), the per-sample confusion of labelled mode against FSM mode (in seconds)
and the distribution of detection delays.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from .events import EventKind, EventStream
from .fsm import Timeline
from .trial import Trial, gt_transitions
from .types import (
    DEFAULT_EARLY_S,
    DEFAULT_LATE_STRIDES,
    MODES,
    TRANSITIONS,
    UNLABELLED,
    Mode,
    Transition,
)

FALLBACK_WINDOW_S = 1.2
FloatArray = npt.NDArray[np.float64]
ConfusionArray = npt.NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class AccuracyConfig:
    """Matching window around each ground-truth transition.

    ``early_s`` is how long before the label a switch still counts (observers
    label late rather than early, but allow for it). ``window_s`` None means
    ``late_strides`` gait cycles after the label: the trial's median HS–HS
    interval, or ``FALLBACK_WINDOW_S`` when the trial has fewer than two heel
    strikes. The defaults (1.0 s, one stride) are the paper's "within a
    one-step delay" (ARCHITECTURE 2.3).
    """

    early_s: float = DEFAULT_EARLY_S
    window_s: float | None = None
    late_strides: float = DEFAULT_LATE_STRIDES

    def __post_init__(self) -> None:
        if not (math.isfinite(self.early_s) and self.early_s >= 0):
            raise ValueError(f"early_s must be a finite number ≥ 0, not {self.early_s}")
        if not (math.isfinite(self.late_strides) and self.late_strides > 0):
            raise ValueError(f"late_strides must be a finite number > 0, not {self.late_strides}")
        if self.window_s is not None and not (math.isfinite(self.window_s) and self.window_s > 0):
            raise ValueError(f"window_s must be a finite number > 0, not {self.window_s}")

    def window_for(self, events: EventStream) -> float:
        """The late edge of the matching window for one trial (s after the label)."""
        if self.window_s is not None:
            return self.window_s
        return self.late_strides * gait_cycle_s(events)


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


Confusion = tuple[tuple[float, ...], ...]


def _no_confusion() -> ConfusionArray:
    return np.zeros((len(MODES), len(MODES)), dtype=np.float64)


def _as_tuple(array: ConfusionArray) -> Confusion:
    return tuple(tuple(float(v) for v in row) for row in array)


@dataclass(frozen=True)
class TrialAccuracy:
    """Per-transition outcome of one trial, and what its FSM output costs the user.

    ``confusion_s[g][f]`` is the time (s) during which the ground truth was mode
    code ``g`` and the FSM output mode code ``f`` (unlabelled samples are left
    out); ``labelled_s`` is its sum, the time the minute rates are taken over.
    """

    name: str
    window_s: float
    detections: tuple[Detection, ...]
    false_switches: tuple[FalseSwitch, ...]
    confusion_s: Confusion = field(default_factory=lambda: _as_tuple(_no_confusion()))

    @property
    def confusion(self) -> ConfusionArray:
        """``confusion_s`` as an array (rows: labelled mode, columns: FSM mode)."""
        return np.asarray(self.confusion_s, dtype=np.float64)

    def counts(self) -> dict[Transition, Counts]:
        """Correct/total per transition type (all six, zeros included)."""
        out = dict.fromkeys(TRANSITIONS, Counts())
        for d in self.detections:
            out[d.transition] = out[d.transition] + Counts(int(d.detected), 1)
        return out

    @property
    def labelled_s(self) -> float:
        """Time with a ground-truth label (s)."""
        return float(self.confusion.sum())

    @property
    def wrong_mode_s(self) -> float:
        """Time during which the FSM was in another mode than the label (s)."""
        return float(self.confusion.sum() - np.trace(self.confusion))


@dataclass(frozen=True)
class AccuracyReport:
    """Accuracy pooled over trials, with false switches, wrong-mode time and delays."""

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

    @property
    def n_false_switches(self) -> int:
        """False FSM switches over all trials."""
        return sum(len(t.false_switches) for t in self.trials)

    @property
    def labelled_s(self) -> float:
        """Labelled time over all trials (s)."""
        return sum(t.labelled_s for t in self.trials)

    @property
    def false_switches_per_min(self) -> float:
        """False switches per minute of labelled time; NaN without labelled time."""
        minutes = self.labelled_s / 60.0
        return self.n_false_switches / minutes if minutes > 0 else math.nan

    def false_switches_by_change(self) -> dict[tuple[Mode, Mode], int]:
        """False switches per ``(from, to)``, only the changes that happened, in FSM order."""
        out: dict[tuple[Mode, Mode], int] = {}
        for trial in self.trials:
            for f in trial.false_switches:
                out[f.source, f.target] = out.get((f.source, f.target), 0) + 1
        return dict(sorted(out.items(), key=lambda kv: (kv[0][0].code, kv[0][1].code)))

    def confusion_s(self) -> ConfusionArray:
        """Labelled mode × FSM mode (s), summed over trials (rows: label, columns: FSM)."""
        total = _no_confusion()
        for trial in self.trials:
            total = total + trial.confusion
        return total

    @property
    def wrong_mode_s(self) -> float:
        """Time in a wrong mode over all trials (s)."""
        return sum(t.wrong_mode_s for t in self.trials)

    def wrong_mode_by_mode(self) -> dict[Mode, tuple[float, float]]:
        """Per labelled mode: ``(seconds in a wrong mode, labelled seconds of that mode)``."""
        confusion = self.confusion_s()
        return {
            mode: (float(row.sum() - row[mode.code]), float(row.sum()))
            for mode, row in zip(MODES, confusion, strict=True)
        }

    def delays_s(self) -> FloatArray:
        """Delays (s, switch minus label) of every detected transition, in trial order."""
        return np.asarray(
            [d.delay_s for t in self.trials for d in t.detections if d.delay_s is not None],
            dtype=np.float64,
        )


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
    window = cfg.window_for(events)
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
    confusion = _as_tuple(confusion_seconds(trial, timeline))
    return TrialAccuracy(trial.name, window, tuple(detections), false_switches, confusion)


def confusion_seconds(trial: Trial, timeline: Timeline) -> ConfusionArray:
    """Labelled mode × FSM mode in seconds (each sample lasts one sample period)."""
    assert trial.mode is not None
    gt = np.asarray(trial.mode, dtype=np.int64)
    fsm = timeline.mode_per_sample().astype(np.int64)
    labelled = gt != UNLABELLED
    n = len(MODES)
    counts = np.bincount(gt[labelled] * n + fsm[labelled], minlength=n * n).reshape(n, n)
    period = 1.0 / trial.sample_rate_hz if len(trial) >= 2 else 0.0
    return counts.astype(np.float64) * period


def lost_detections(before: AccuracyReport, after: AccuracyReport) -> int:
    """Ground-truth transitions (all six types) detected in ``before`` and missed in ``after``.

    Both reports must be of the same trials in the same order (e.g. current and proposed
    thresholds on the same unseen trials); a mismatch is a ValueError.
    """
    lost = 0
    for tb, ta in zip(before.trials, after.trials, strict=True):
        for db, da in zip(tb.detections, ta.detections, strict=True):
            if db.transition is not da.transition or db.gt_time_s != da.gt_time_s:
                raise ValueError("the two reports are not of the same trials")
            lost += db.detected and not da.detected
    return lost


def pool(trials: Iterable[TrialAccuracy]) -> AccuracyReport:
    """Pool per-trial outcomes into one report."""
    return AccuracyReport(tuple(trials))


def report_dict(report: AccuracyReport, *, with_trials: bool = True) -> dict[str, object]:
    """Return the JSON shape of ``exotune evaluate --json`` (docs/cli.md).

    Beside the counts of eq. 10: ``labelled_s``, ``false_switches`` (count, per minute of
    labelled time, by from → to), ``wrong_mode`` (seconds and percent, overall and per
    labelled mode), ``confusion_s`` (rows: labelled mode, columns: FSM mode, in the order
    of ``modes``) and ``delays_s`` (n, median, p90, max of the detected transitions).
    """
    out: dict[str, object] = {
        "transitions": {t.value: _counts_dict(c) for t, c in report.counts().items()},
        "overall": _counts_dict(report.overall()),
        **feel_dict(report),
    }
    if with_trials:
        out["trials"] = [_trial_dict(t) for t in report.trials]
    return out


def feel_dict(report: AccuracyReport) -> dict[str, object]:
    """What the user feels, as JSON: false switches, wrong-mode time, confusion, delays."""
    labelled = report.labelled_s
    by_mode = {
        mode.value: {"s": wrong, "labelled_s": total, "pct": _pct(wrong, total)}
        for mode, (wrong, total) in report.wrong_mode_by_mode().items()
    }
    delays = report.delays_s()
    return {
        "labelled_s": labelled,
        "false_switches": {
            "count": report.n_false_switches,
            "per_min": _finite(report.false_switches_per_min),
            "by_change": [
                {"from": a.value, "to": b.value, "count": n}
                for (a, b), n in report.false_switches_by_change().items()
            ],
        },
        "wrong_mode": {
            "s": report.wrong_mode_s,
            "pct": _pct(report.wrong_mode_s, labelled),
            "by_mode": by_mode,
        },
        "confusion_s": {
            "modes": [m.value for m in MODES],
            "rows": report.confusion_s().tolist(),
        },
        "delays_s": _delay_stats(delays),
    }


def _delay_stats(delays: FloatArray) -> dict[str, object]:
    if not len(delays):
        return {"n": 0, "median": None, "p90": None, "max": None}
    median, p90 = np.percentile(delays, [50, 90])
    return {
        "n": len(delays),
        "median": float(median),
        "p90": float(p90),
        "max": float(delays.max()),
    }


def _pct(part: float, whole: float) -> float | None:
    return 100.0 * part / whole if whole > 0 else None


def _finite(value: float) -> float | None:
    return None if not math.isfinite(value) else float(value)


def _counts_dict(c: Counts) -> dict[str, object]:
    acc = c.accuracy
    return {
        "correct": c.correct,
        "total": c.total,
        "accuracy": None if math.isnan(acc) else acc,
    }


def _trial_dict(trial: TrialAccuracy) -> dict[str, object]:
    return {
        "name": trial.name,
        "window_s": trial.window_s,
        "labelled_s": trial.labelled_s,
        "wrong_mode_s": trial.wrong_mode_s,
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
