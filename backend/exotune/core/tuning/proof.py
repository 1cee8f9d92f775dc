"""Thresholds proven on unseen trials: leave-one-trial-out, or every trial for a set none trained.

The evaluation split, when it holds enough of the pair's transitions, is judged directly
(:func:`exotune.core.verdict.judge`); with fewer, every labelled trial is judged in turn with
the proposal of the same method run on the other trials (:func:`cross_validate`). A set that
no tuning run proposed (written by hand, imported) trained on none of the subject's trials,
so all of them are unseen (:func:`judge_untrained`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

from ..accuracy import AccuracyReport, TrialAccuracy
from ..pipeline import ProcessedTrial, process_trial
from ..trial import Trial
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


def judge_untrained(
    trials: Sequence[Trial],
    base: ThresholdSet,
    proposal: ThresholdSet,
    *,
    basis: str = "labelled trials",
) -> Verdict:
    """A proposal that trained on none of ``trials``, judged on all of them against ``base``.

    ``basis`` names those trials in the verdict (``"labelled trials"``: the subject's;
    ``"live trials"``: a personalization run's session trials its candidate did not see).

    Each set runs with its own THR band and detector settings (a hand-written set may change
    them). A trial either set cannot process is left out with a note; with none left, there
    is no proof (basis ``"none"``: the proposal is unproven).
    """
    before: list[TrialAccuracy] = []
    after: list[TrialAccuracy] = []
    names: list[str] = []
    notes: list[str] = []
    for k, trial in enumerate(trials):
        name = trial.name or f"trial {k + 1}"
        try:
            old, new = process_trial(trial, base), process_trial(trial, proposal)
            pair = (old.accuracy(base), new.accuracy(proposal))
        except ValueError as exc:
            notes.append(f"not judged on {name}: {exc}")
            continue
        before.append(pair[0])
        after.append(pair[1])
        names.append(name)
    return judge(
        AccuracyReport(tuple(before)),
        AccuracyReport(tuple(after)),
        basis=basis if names else "none",
        trials=tuple(names),
        changed=proposal != base,
        notes=tuple(notes),
    )
