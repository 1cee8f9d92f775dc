"""Objective J(TH) for tuning one threshold pair (paper Algorithm 2, ARCHITECTURE 2.4).

For the pair's *class1* (sit, stair ascent or stair descent) J sums, over every
sample of every training trial,

* ``C1`` where the ground truth is class1 and the FSM output is not, and
* ``C2`` where the ground truth is walk and the FSM output is not, once the
  ground truth has been class1 at least once earlier in the same trial,

plus a regularization term (:func:`regularization`). Unlabelled samples (-1)
add nothing. That is ``variant="paper"``, Algorithm 2 exactly.

``variant="guarded"`` charges ``C2`` wherever the
ground truth is a labelled mode other than class1 and the FSM output differs from
it, from the first sample on. Algorithm 2 charges nothing when the FSM enters
class1 *before* the first class1 label, or sits in class1 while the person sits
or climbs another staircase, so its minimum can lie at thresholds that break the
other transitions (docs/reproduction.md: 8 of 20 simulated outlier subjects lost
2-7 detections of other transitions at the paper-J minimum). The guarded
variant keeps the paper's C1/C2 weights and differs only on those samples.

``variant="strict"`` (exotune's default for tuning, ARCHITECTURE 2.9) is the guarded
J plus a cost for every **false switch**: every change of the FSM state that is not
the change of a ground-truth transition within its accuracy window (``early_s``
before the label to one gait cycle after it, as :mod:`exotune.core.accuracy`
matches them) costs ``C_SWITCH_S`` seconds of class1-weighted wrong mode, i.e.
``C1 · f_s · C_SWITCH_S``. The per-sample terms weigh a flicker by its few samples
only (an FSM that drops from stair ascent to walk for one step mid-stair costs
0.3 s of C1), although the user feels two changes of assistance; with the switch
cost, one false switch weighs as much as a second of the class1 mode missed. The
sample terms still dominate a missed transition (a 5-s epoch missed costs five
false switches), so charging switches never makes missing a transition cheaper
than detecting it with one false switch. Each state change the FSM makes counts,
also two on one sample (which the timeline shows as one).

The detectors do not depend on thresholds, so a subject's events are detected
once; each evaluation only replays the FSM. Both the FSM output and the ground
truth are piecewise constant, so J is a telescoping sum over FSM switches of
per-state prefix costs ``P_s(k) = Σ_{j<k} cost(GT_j, s)``, which are looked up
at event positions: O(events) per evaluation, never O(samples).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..accuracy import AccuracyConfig
from ..events import EventKind, swing_confirmed
from ..fsm import next_state, transition_rule
from ..pipeline import ProcessedTrial
from ..trial import gt_transitions
from ..types import (
    DEFAULT_OBJECTIVE,
    MODE_CODES,
    MODES,
    OBJECTIVE_VARIANTS,
    UNLABELLED,
    Mode,
    Pair,
    ThresholdSet,
)
from .result import TuningError

C1 = 0.005
C2 = 0.001
ALPHA = 2e-5
#: One false switch costs as much as this many seconds of the class1 mode missed (C1 per sample).
C_SWITCH_S = 1.0
#: Regularization limit per pair and the side on which it applies (paper section II-E).
REGULARIZATION: dict[Pair, tuple[float, str]] = {
    Pair.STAIR_ASCENT: (55.0, "above"),
    Pair.STAIR_DESCENT: (5.0, "below"),
}

#: Objective variants: Algorithm 2 exactly, with the guard, with the guard and switch costs.
VARIANTS = OBJECTIVE_VARIANTS
#: The variant tuning minimizes unless told otherwise.
DEFAULT_VARIANT = DEFAULT_OBJECTIVE

_WALK = MODE_CODES[Mode.WALK]
_N_STATES = len(MODES)
_IDENTITY = tuple(range(_N_STATES))
_ZERO = (0.0,) * _N_STATES
#: Event kind that carries the ICF of each pair's (walk → class1, class1 → walk) rule.
_PAIR_KINDS: dict[Pair, tuple[int, int]] = {
    Pair.SIT: (int(EventKind.THR_UP), int(EventKind.THR_DOWN)),
    Pair.STAIR_ASCENT: (int(EventKind.MHF), int(EventKind.MHF)),
    Pair.STAIR_DESCENT: (int(EventKind.HS), int(EventKind.HS)),
}

# One step of the compiled replay: the composite of the fixed-threshold events
# since the previous tuned event (next state and cost per entry state), then the
# tuned event itself: (seg_next, seg_cost, is_go, is_back, value, d, go_cost, back_cost),
# the last two the false-switch costs of switching there (0 for an expected switch).
_Step = tuple[tuple[int, ...], tuple[float, ...], bool, bool, float, float, float, float]
# One fixed-threshold event that switches some state: next state, prefix costs and
# the false-switch cost of the switch, per entry state.
_Entry = tuple[tuple[int, ...], tuple[float, ...], tuple[float, ...]]


def regularization(pair: Pair, values: tuple[float, float], alpha: float = ALPHA) -> float:
    """Return the paper's penalty ``α/2 · ‖TH − [limit, limit]‖²`` where it applies.

    W-SA/SA-W: when either threshold exceeds 55; W-SD/SD-W: when either is below 5;
    W-S/S-W: never (the paper gives no limit for that pair).
    """
    rule = REGULARIZATION.get(pair)
    if rule is None:
        return 0.0
    limit, side = rule
    a, b = values
    triggered = (a > limit or b > limit) if side == "above" else (a < limit or b < limit)
    if not triggered:
        return 0.0
    return alpha / 2.0 * ((a - limit) ** 2 + (b - limit) ** 2)


class Objective:
    """J of one subject's training trials as a function of one pair's two thresholds.

    Parameters
    ----------
    trials
        Labelled training trials with their events (``process_trial``).
    pair
        The pair being tuned; its two thresholds are the arguments of ``__call__``.
    base
        The other four thresholds are taken from here and held fixed.
    c1, c2, alpha
        Penalty constants (paper: 0.005, 0.001, 2e-5).
    variant
        ``"paper"`` (Algorithm 2), ``"guarded"`` or ``"strict"`` (see the module docstring).
    switch_s
        ``"strict"`` only: the cost of one false switch in seconds of class1 wrong mode.
    window
        ``"strict"`` only: the accuracy window that decides which switches are expected.

    Notes
    -----
    "After a class1 epoch" (the paper's *transition_to_class1_happened_before*)
    is defined from the ground truth: the C2 term counts a sample once the GT
    has been class1 at some earlier sample of the same trial, and does not reset
    when the GT returns to walk. The regularization is added once per
    evaluation, not per trial. J counts samples, so it scales with the sample
    rate, as in the paper. The FSM starts every trial in walk, as ``replay`` does.

    Building the objective compiles each trial once: events whose kind carries
    the tuned pair's ICF are kept (the NaN ICF-2 of an HS without MHF never
    switches and is dropped); all other events are judged against the fixed
    thresholds, those that switch no state are dropped, and each run of the rest
    between two tuned events becomes one table ``entry state → (exit state, cost)``.
    The result is exactly what ``replay(...).mode_per_sample()`` gives.
    """

    def __init__(
        self,
        trials: Sequence[ProcessedTrial],
        pair: Pair,
        base: ThresholdSet,
        *,
        c1: float = C1,
        c2: float = C2,
        alpha: float = ALPHA,
        variant: str = "paper",
        switch_s: float = C_SWITCH_S,
        window: AccuracyConfig | None = None,
    ) -> None:
        if variant not in VARIANTS:
            raise TuningError(f"unknown objective variant {variant!r}; use one of {VARIANTS}")
        if not trials:
            raise TuningError("the objective needs at least one training trial")
        self.pair = pair
        self.base = base
        self.alpha = alpha
        self.variant = variant
        self.n_evaluations = 0
        self._go, self._back = pair.transitions
        self._class1 = MODE_CODES[self._go.target]
        costs = _Costs(c1, c2, switch_s if variant == "strict" else 0.0, variant)
        steps: list[_Step] = []
        for processed in trials:
            steps.extend(_compile_trial(processed, pair, base, self._class1, costs, window))
        self._steps = steps

    def thresholds(self, pair_values: tuple[float, float]) -> ThresholdSet:
        """The base set with the pair's two thresholds replaced."""
        return self.base.with_values({self._go: pair_values[0], self._back: pair_values[1]})

    def __call__(self, pair_values: tuple[float, float]) -> float:
        """Return J for ``(th[walk → class1], th[class1 → walk])``."""
        a, b = float(pair_values[0]), float(pair_values[1])
        self.n_evaluations += 1
        class1 = self._class1
        walk = _WALK
        state = walk
        total = 0.0
        for seg_next, seg_cost, is_go, is_back, value, d, go_cost, back_cost in self._steps:
            total += seg_cost[state]
            state = seg_next[state]
            if state == walk:
                if is_go and value > a:
                    state = class1
                    total += d + go_cost
            elif state == class1 and is_back and value < b:
                state = walk
                total += back_cost - d
        return total + regularization(self.pair, (a, b), self.alpha)


@dataclass(frozen=True, slots=True)
class _Costs:
    """The constants one variant charges: per sample (C1, C2) and per false switch (s)."""

    c1: float
    c2: float
    switch_s: float
    variant: str


def _compile_trial(
    processed: ProcessedTrial,
    pair: Pair,
    base: ThresholdSet,
    class1: int,
    costs: _Costs,
    window: AccuracyConfig | None,
) -> list[_Step]:
    """Compile one trial into replay steps; the last step closes the trial."""
    trial, events = processed.trial, swing_confirmed(processed.events)  # as ``replay`` does
    if trial.mode is None or not bool(np.any(trial.mode != UNLABELLED)):
        raise TuningError(f"{trial.name or 'a training trial'} has no ground-truth labels")
    prefix_costs = _prefix_costs(np.asarray(trial.mode, dtype=np.int64), class1, costs)
    switch_cost = _switch_costs(processed, costs, window)
    kind_go, kind_back = _PAIR_KINDS[pair]
    table = transition_rule(base)
    steps: list[_Step] = []
    segment: list[_Entry] = []
    for idx, t, kind, value in zip(
        events.index.tolist(),
        events.time_s.tolist(),
        events.kind.tolist(),
        events.value.tolist(),
        strict=True,
    ):
        if kind in (kind_go, kind_back):
            if math.isnan(value):
                continue  # NaN never switches (and tuned kinds only act in walk/class1)
            seg_next, seg_cost = _compose(segment)
            at = prefix_costs(idx)
            d = at[_WALK] - at[class1]
            go_cost, back_cost = switch_cost(t, _WALK, class1), switch_cost(t, class1, _WALK)
            steps.append(
                (
                    seg_next,
                    seg_cost,
                    kind == kind_go,
                    kind == kind_back,
                    value,
                    d,
                    go_cost,
                    back_cost,
                )
            )
            segment = []
            continue
        nxt = tuple(next_state(table, s, kind, value) for s in range(_N_STATES))
        if nxt != _IDENTITY:
            penalty = tuple(
                switch_cost(t, s, nxt[s]) if nxt[s] != s else 0.0 for s in range(_N_STATES)
            )
            segment.append((nxt, prefix_costs(idx), penalty))
    # Closing step: last fixed events, then the cost of the final state up to the end,
    # then back to walk for the next trial.
    seg_next, seg_cost = _compose(segment)
    end_costs = prefix_costs(len(trial.mode))
    closing = tuple(seg_cost[s] + end_costs[seg_next[s]] for s in range(_N_STATES))
    steps.append(((_WALK,) * _N_STATES, closing, False, False, math.nan, 0.0, 0.0, 0.0))
    return steps


def _prefix_costs(
    gt: npt.NDArray[np.int64], class1: int, costs: _Costs
) -> Callable[[int], tuple[float, ...]]:
    """``P_s(k)``: per state s, the cost of being in s on every sample before position k."""
    n = len(gt)
    is_class1 = gt == class1
    # Per state s, the number of samples before each position where being in s costs
    # C1 (cost1[s]) and where it costs C2 (cost2[s]).
    zero = np.zeros((_N_STATES, 1), dtype=np.int64)
    states = np.arange(_N_STATES)[:, None]
    c1_mask = is_class1[None, :] & (states != class1)
    if costs.variant == "paper":
        hits = np.flatnonzero(is_class1)
        first = int(hits[0]) if len(hits) else n
        after_walk = (gt == _WALK) & (np.arange(n) > first)
        c2_mask = after_walk[None, :] & (states != _WALK)
    else:
        other = ~is_class1 & (gt != UNLABELLED)
        c2_mask = other[None, :] & (gt[None, :] != states)
    cum1 = np.concatenate((zero, np.cumsum(c1_mask, axis=1)), axis=1)
    cum2 = np.concatenate((zero, np.cumsum(c2_mask, axis=1)), axis=1)
    c1, c2 = costs.c1, costs.c2

    def prefix_costs(position: int) -> tuple[float, ...]:
        return tuple(
            c1 * float(cum1[s, position]) + c2 * float(cum2[s, position]) for s in range(_N_STATES)
        )

    return prefix_costs


def _switch_costs(
    processed: ProcessedTrial, costs: _Costs, window: AccuracyConfig | None
) -> Callable[[float, int, int], float]:
    """The cost of the FSM switching ``a → b`` at time t: 0 when a GT transition expects it."""
    if costs.switch_s <= 0:
        return lambda *_: 0.0
    trial, events = processed.trial, processed.events
    assert trial.mode is not None
    if len(trial) < 2:
        raise TuningError(f"{trial.name or 'a training trial'} has fewer than two samples")
    cfg = window or AccuracyConfig()
    late = cfg.window_for(events)
    expected: dict[tuple[int, int], list[float]] = {}
    for gt in gt_transitions(trial.mode, trial.time_s):
        key = (gt.transition.source.code, gt.transition.target.code)
        expected.setdefault(key, []).append(gt.time_s)
    cost = costs.c1 * trial.sample_rate_hz * costs.switch_s

    def switch_cost(t: float, a: int, b: int) -> float:
        for t_gt in expected.get((a, b), ()):
            if t_gt - cfg.early_s <= t <= t_gt + late:
                return 0.0
        return cost

    return switch_cost


def _compose(segment: list[_Entry]) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """Fold a run of fixed-threshold events into ``(exit state, cost)`` per entry state."""
    if not segment:
        return _IDENTITY, _ZERO
    exits: list[int] = []
    costs: list[float] = []
    for entry in range(_N_STATES):
        state, cost = entry, 0.0
        for nxt, prefix, penalty in segment:
            new = nxt[state]
            if new != state:
                cost += prefix[state] - prefix[new] + penalty[state]
                state = new
        exits.append(state)
        costs.append(cost)
    return tuple(exits), tuple(costs)


def objective_value(
    trials: Sequence[ProcessedTrial],
    pair: Pair,
    thresholds: ThresholdSet,
    *,
    variant: str = DEFAULT_VARIANT,
) -> float:
    """J of ``thresholds`` on some labelled trials (e.g. the trial just recorded live)."""
    go, back = pair.transitions
    objective = Objective(trials, pair, thresholds, variant=variant)
    return objective((thresholds[go], thresholds[back]))
