"""The literal per-sample oracle of the objective J, shared by the tests and the benchmark."""

from __future__ import annotations

from collections.abc import Sequence

from exotune.core.accuracy import AccuracyConfig
from exotune.core.events import swing_confirmed
from exotune.core.fsm import next_state, replay, transition_rule
from exotune.core.pipeline import ProcessedTrial
from exotune.core.trial import gt_transitions
from exotune.core.tuning import ALPHA, C1, C2
from exotune.core.tuning.objective import C_SWITCH_S
from exotune.core.types import Mode, Pair, ThresholdSet

WALK = Mode.WALK.code


def oracle_j(
    trials: Sequence[ProcessedTrial],
    pair: Pair,
    thresholds: ThresholdSet,
    variant: str = "paper",
) -> float:
    """J of Algorithm 2, literally: loop over every sample of every trial.

    Each sample labelled class 1 (the target of the pair's first transition) that the
    replayed FSM does not call class 1 costs C1; each sample labelled walk that the FSM
    does not call walk costs C2, once a class-1 sample has occurred in that trial.
    Unlabelled samples cost nothing.  The stair pairs' regularization term is added once.
    ``variant="guarded"``: instead, every sample labelled a mode other than class 1 that
    the FSM does not call that mode costs C2, from the first sample on.
    ``variant="strict"``: the guarded J plus, for every state change of the FSM (event by
    event) that no ground-truth transition of the same from → to expects within
    [t_gt − 1 s, t_gt + one gait cycle], C1 · f_s · C_SWITCH_S.
    The event-based ``Objective`` must agree with this to rounding.
    """
    go, back = pair.transitions
    class1 = go.target.code
    j = 0.0
    for processed in trials:
        fsm = replay(processed.events, thresholds).mode_per_sample()
        gt = processed.trial.mode
        assert gt is not None
        happened_before = False
        for k in range(len(gt)):
            if gt[k] == class1 and fsm[k] != class1:
                j += C1
            if variant == "paper":
                if happened_before and gt[k] == WALK and fsm[k] != WALK:
                    j += C2
            elif gt[k] not in (class1, -1) and fsm[k] != gt[k]:
                j += C2
            if gt[k] == class1:
                happened_before = True
        if variant == "strict":
            j += _false_switch_cost(processed, thresholds)
    a, b = thresholds[go], thresholds[back]
    if pair is Pair.STAIR_ASCENT and (a > 55 or b > 55):
        j += ALPHA / 2 * ((a - 55) ** 2 + (b - 55) ** 2)
    if pair is Pair.STAIR_DESCENT and (a < 5 or b < 5):
        j += ALPHA / 2 * ((a - 5) ** 2 + (b - 5) ** 2)
    return j


def _false_switch_cost(processed: ProcessedTrial, thresholds: ThresholdSet) -> float:
    """Every FSM state change, event by event, that no GT transition expects, priced."""
    trial, events = processed.trial, swing_confirmed(processed.events)  # what replay judges
    assert trial.mode is not None
    window = AccuracyConfig()
    late = window.window_for(events)
    gts = gt_transitions(trial.mode, trial.time_s)
    table = transition_rule(thresholds)
    state, cost = WALK, 0.0
    for t, kind, value in zip(events.time_s, events.kind, events.value, strict=True):
        new = next_state(table, state, int(kind), float(value))
        if new == state:
            continue
        expected = any(
            g.transition.source.code == state
            and g.transition.target.code == new
            and g.time_s - window.early_s <= t <= g.time_s + late
            for g in gts
        )
        if not expected:
            cost += C1 * trial.sample_rate_hz * C_SWITCH_S
        state = new
    return cost
