"""Trial → events → FSM timeline → accuracy, and ICF samples for training.

This is the one place that chains the core steps; the CLI, the server and the
tuning code call it rather than wiring detectors and FSM themselves.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .accuracy import AccuracyConfig, AccuracyReport, TrialAccuracy, match_transitions
from .events import EventKind, EventStream, detect_events
from .fsm import Timeline, replay
from .trial import Trial, gt_transitions
from .types import ICF, ICF_OF, MODE_CODES, ThresholdSet, Transition

#: The event at which the FSM judges each transition's ICF (fsm.transition_rule's table).
EVENT_OF_TRANSITION: dict[Transition, EventKind] = {
    Transition.W_S: EventKind.THR_UP,
    Transition.S_W: EventKind.THR_DOWN,
    Transition.W_SA: EventKind.MHF,
    Transition.SA_W: EventKind.MHF,
    Transition.W_SD: EventKind.HS,
    Transition.SD_W: EventKind.HS,
}


@dataclass(frozen=True, eq=False)
class ProcessedTrial:
    """A trial with its (threshold-independent) event stream."""

    trial: Trial
    events: EventStream

    def timeline(self, thresholds: ThresholdSet) -> Timeline:
        """Replay the FSM with some thresholds."""
        return replay(self.events, thresholds)

    def accuracy(
        self, thresholds: ThresholdSet, config: AccuracyConfig | None = None
    ) -> TrialAccuracy:
        """Accuracy of this trial with some thresholds."""
        return match_transitions(self.trial, self.events, self.timeline(thresholds), config)


def process_trial(trial: Trial, thresholds: ThresholdSet) -> ProcessedTrial:
    """Detect the events of a trial with the band and detector settings of ``thresholds``."""
    try:
        events = detect_events(trial, thresholds.thr_band_deg, thresholds.detector)
    except ValueError as exc:
        raise ValueError(f"{trial.name or 'trial'}: {exc}") from None
    return ProcessedTrial(trial, events)


def evaluate(
    trials: Iterable[Trial | ProcessedTrial],
    thresholds: ThresholdSet,
    config: AccuracyConfig | None = None,
) -> AccuracyReport:
    """Accuracy of ``thresholds`` over labelled trials, pooled."""
    out = []
    for item in trials:
        processed = item if isinstance(item, ProcessedTrial) else process_trial(item, thresholds)
        out.append(processed.accuracy(thresholds, config))
    return AccuracyReport(tuple(out))


class UnmatchedTransition(NamedTuple):
    """A labelled transition with no event of its kind in its transition cycle."""

    trial: str
    time_s: float


@dataclass(frozen=True, eq=False)
class IcfObservations:
    """ICF values of one transition type: at its GT transitions and at steady source-mode events.

    Attributes
    ----------
    transition, icf
        The transition type and the ICF it is decided on.
    positives
        The ICF of each labelled transition's transition cycle (in trial order).
    negatives
        The ICF at steady-state events of the source mode.
    labelled
        How many ground-truth transitions of this type the trials hold.
    unmatched
        The labelled transitions without an event of the transition's kind in their
        cycle (``labelled == len(positives) + len(unmatched)``).
    """

    transition: Transition
    icf: ICF
    positives: np.ndarray
    negatives: np.ndarray
    labelled: int = 0
    unmatched: tuple[UnmatchedTransition, ...] = ()


def icf_observations(
    processed: Sequence[ProcessedTrial],
    transition: Transition,
    *,
    lead_s: float = 0.5,
    config: AccuracyConfig | None = None,
) -> IcfObservations:
    """Collect ICF samples of one transition type from labelled trials (ARCHITECTURE 2.7).

    Positive: for each ground-truth transition of the type, the first event of the
    transition's kind at or after ``t_gt − lead_s`` (observers label after the real
    moment, so the cycle's event may lie shortly before the label) and before the next
    labelled transition of the trial: the transition cycle. The thresholds play no part,
    so a subject whose transitions the FSM misses still has its transition cycles.
    Negative: events of that kind while the ground truth is the transition's source
    mode and no GT transition lies within a gait cycle (the accuracy window) + ``lead_s``
    (steady state).

    Notes
    -----
    The cycle ends at the next label, not one gait cycle after this one: a stand-up
    through the THR band or a slow first stair step can take longer than the median
    stride of the trial (simulated misaligned subjects stand up through the band
    0.8-0.95 s after the S-W label with a 0.91 s stride), and cutting there left such a
    subject without the two cycles statistics-based tuning needs.
    """
    cfg = config or AccuracyConfig()
    kind = EVENT_OF_TRANSITION[transition]
    positives: list[float] = []
    negatives: list[float] = []
    unmatched: list[UnmatchedTransition] = []
    labelled = 0
    source_code = MODE_CODES[transition.source]
    for p in processed:
        trial, ev = p.trial, p.events
        if trial.mode is None:
            continue
        window = cfg.window_for(ev)
        mask = ev.of_kind(kind) & np.isfinite(ev.value)
        t_ev, v_ev, i_ev = ev.time_s[mask], ev.value[mask], ev.index[mask]
        gts = gt_transitions(trial.mode, trial.time_s)
        gt_times = np.asarray([g.time_s for g in gts])
        for k, gt in enumerate(gts):
            if gt.transition is not transition:
                continue
            labelled += 1
            start = gt.time_s - lead_s
            if k > 0:
                start = max(start, gts[k - 1].time_s)
            end = gts[k + 1].time_s if k + 1 < len(gts) else math.inf
            hit = np.flatnonzero((t_ev >= start) & (t_ev < end))
            if len(hit):
                positives.append(float(v_ev[hit[0]]))
            else:
                unmatched.append(UnmatchedTransition(trial.name or "(unnamed trial)", gt.time_s))
        for t, v, i in zip(t_ev.tolist(), v_ev.tolist(), i_ev.tolist(), strict=True):
            if trial.mode[i] != source_code:
                continue
            if len(gt_times) and np.min(np.abs(gt_times - t)) <= window + lead_s:
                continue
            negatives.append(v)
    return IcfObservations(
        transition,
        ICF_OF[transition],
        np.asarray(positives, dtype=np.float64),
        np.asarray(negatives, dtype=np.float64),
        labelled,
        tuple(unmatched),
    )
