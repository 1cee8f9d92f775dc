"""A misalignment mapping judged like tuned thresholds: on trials it was not fitted on.

The paper reports what the mapping does to recognition (its Fig. 5). Here it is measured with
the same figures as tuning (:mod:`exotune.core.verdict`): the trials' detections, false
switches and wrong-mode time with the measured angle (before) and with the mapped angle
(after), the thresholds fixed. Fixed weights (the paper's Table II preset, a weights file) are
judged on the labelled trials given; weights fitted here are judged by leave-one-trial-out (each
trial mapped with the weights fitted on the others' cycles). A mapping that loses detections or
adds false switches there is not offered (``Verdict.offered``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..accuracy import AccuracyReport, TrialAccuracy
from ..events import EventKind
from ..pipeline import evaluate, process_trial
from ..trial import Trial
from ..trialio import THIGH_ANGLE_RANGE_DEG
from ..types import MODE_CODES, Mode, ThresholdSet
from ..verdict import Verdict, judge
from .basis import (
    IDENTITY,
    FloatArray,
    MisalignmentError,
    MisalignmentWeights,
    apply_misalignment,
)
from .fit import MisalignmentFit, fit_misalignment


def mapped_trial(trial: Trial, weights: MisalignmentWeights) -> Trial:
    """A copy of the trial with its thigh angle mapped (θ̇ is then re-derived from it).

    Raises :class:`MisalignmentError` when the mapped angle is not finite or leaves the
    valid thigh-angle range: these weights do not fit this trial.
    """
    mapped = apply_misalignment(trial.thigh_angle_deg, trial.sample_rate_hz, weights)
    low, high = THIGH_ANGLE_RANGE_DEG
    if not np.all(np.isfinite(mapped)) or mapped.min() < low or mapped.max() > high:
        raise MisalignmentError(
            f"{trial.name or 'a trial'}: the mapped thigh angle reaches "
            f"{np.nanmin(mapped):.1f}…{np.nanmax(mapped):.1f} deg, outside [{low:g}, {high:g}]; "
            "these weights do not fit this trial"
        )
    meta = dict(trial.metadata) | {"mapping": weights.source}
    return Trial(
        trial.time_s,
        mapped,
        trial.grf,
        mode=trial.mode,
        thigh_velocity_deg_s=None,
        fsm_mode=trial.fsm_mode,
        metadata=meta,
        name=trial.name,
    )


def cycles_of_mode(trial: Trial, mode: Mode) -> tuple[list[FloatArray], list[float]]:
    """Heel-strike-to-heel-strike cycles lying wholly in one ground-truth mode, and durations."""
    processed = process_trial(trial, ThresholdSet.default("ewalk"))
    hs = processed.events.index[processed.events.of_kind(EventKind.HS)]
    cycles: list[FloatArray] = []
    durations: list[float] = []
    code = MODE_CODES[mode]
    assert trial.mode is not None
    for a, b in zip(hs[:-1], hs[1:], strict=True):
        if (trial.mode[a : b + 1] == code).all():
            cycles.append(trial.thigh_angle_deg[a : b + 1])
            durations.append(float(trial.time_s[b] - trial.time_s[a]))
    return cycles, durations


def fit_on_trials(
    trials: Sequence[Trial], mode: Mode, reference: FloatArray
) -> tuple[MisalignmentFit, int]:
    """Fit the weights on the ``mode`` cycles of labelled trials; ``(fit, number of cycles)``."""
    cycles: list[FloatArray] = []
    durations: list[float] = []
    for trial in trials:
        c, d = cycles_of_mode(trial, mode)
        cycles += c
        durations += d
    if not cycles:
        raise MisalignmentError(
            f"no complete heel-strike-to-heel-strike {mode.value} cycles in these trials"
        )
    return fit_misalignment(cycles, reference, cycle_durations_s=durations), len(cycles)


def judge_weights(
    trials: Sequence[Trial], weights: MisalignmentWeights, thresholds: ThresholdSet
) -> Verdict:
    """Fixed weights on labelled trials: the measured angle against the mapped one."""
    mapped = [mapped_trial(t, weights) for t in trials]
    return judge(
        evaluate(trials, thresholds),
        evaluate(mapped, thresholds),
        basis="evaluation trials",
        trials=tuple(t.name or f"trial {k + 1}" for k, t in enumerate(trials)),
        changed=not np.allclose(weights.vector, IDENTITY.vector),
        what="angle",
    )


def cross_validate_fit(
    trials: Sequence[Trial], mode: Mode, reference: FloatArray, thresholds: ThresholdSet
) -> Verdict:
    """Leave-one-trial-out: each trial mapped with the weights fitted on the other trials."""
    before: list[TrialAccuracy] = []
    after: list[TrialAccuracy] = []
    names: list[str] = []
    notes: list[str] = []
    for k, held_out in enumerate(trials):
        name = held_out.name or f"trial {k + 1}"
        try:
            fit, _ = fit_on_trials([*trials[:k], *trials[k + 1 :]], mode, reference)
            mapped = mapped_trial(held_out, fit.weights)
        except MisalignmentError as exc:
            notes.append(f"not held out: {name} ({exc})")
            continue
        before.append(process_trial(held_out, thresholds).accuracy(thresholds))
        after.append(process_trial(mapped, thresholds).accuracy(thresholds))
        names.append(name)
    empty = AccuracyReport(())
    if not names:
        return judge(
            empty, empty, basis="none", trials=(), changed=True, notes=tuple(notes), what="angle"
        )
    return judge(
        AccuracyReport(tuple(before)),
        AccuracyReport(tuple(after)),
        basis="leave-one-trial-out",
        trials=tuple(names),
        changed=True,
        notes=tuple(notes),
        what="angle",
    )
