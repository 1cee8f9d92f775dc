"""Tuned thresholds proven on unseen trials: leave-one-trial-out cross-validation.

The evaluation split, when it holds enough of the pair's transitions, is judged directly
(:func:`exotune.core.verdict.judge`); with fewer, every labelled trial is judged in turn with
the proposal of the same method run on the other trials (:func:`cross_validate`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from ..accuracy import AccuracyReport, TrialAccuracy
from ..pipeline import ProcessedTrial
from ..types import ThresholdSet
from ..verdict import Verdict, judge
from .errors import TuningError


def cross_validate(
    trials: Sequence[ProcessedTrial],
    fit: Callable[[list[ProcessedTrial]], ThresholdSet],
    base: ThresholdSet,
    *,
    changed: bool,
    should_stop: Callable[[], bool] | None = None,
) -> Verdict:
    """Leave-one-trial-out: each trial judged with what ``fit`` proposes from the others.

    A fold whose other trials cannot be tuned (``fit`` raises :class:`TuningError`) is left
    out with a note; with no fold left, or a stop request, there is no proof.
    """
    before: list[TrialAccuracy] = []
    after: list[TrialAccuracy] = []
    names: list[str] = []
    notes: list[str] = []
    empty = AccuracyReport(())
    for k, held_out in enumerate(trials):
        if should_stop is not None and should_stop():
            stopped = ("stopped before the cross-validation finished",)
            return judge(empty, empty, basis="none", trials=(), changed=changed, notes=stopped)
        name = held_out.trial.name or f"trial {k + 1}"
        try:
            fold = fit([*trials[:k], *trials[k + 1 :]])
        except TuningError as exc:
            notes.append(f"not held out: {name} (the other trials cannot be tuned: {exc})")
            continue
        before.append(held_out.accuracy(base))
        after.append(held_out.accuracy(fold))
        names.append(name)
    if not names:
        return judge(empty, empty, basis="none", trials=(), changed=changed, notes=tuple(notes))
    return judge(
        AccuracyReport(tuple(before)),
        AccuracyReport(tuple(after)),
        basis="leave-one-trial-out",
        trials=tuple(names),
        changed=changed,
        notes=tuple(notes),
    )
