"""The FSM transition table, exhaustively: each state × each event × above/below threshold."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from exotune.core.events import EventKind, EventStream
from exotune.core.fsm import replay
from exotune.core.types import MODES, Mode, ThresholdSet, Transition
from factories import event_stream

TH = ThresholdSet.default("ewalk")

# (state, event) → (transition that may fire, fires when value is above the threshold)
EXPECTED = {
    (Mode.WALK, EventKind.MHF): (Transition.W_SA, True),
    (Mode.WALK, EventKind.HS): (Transition.W_SD, True),
    (Mode.WALK, EventKind.THR_UP): (Transition.W_S, True),
    (Mode.STAIR_ASCENT, EventKind.MHF): (Transition.SA_W, False),
    (Mode.STAIR_DESCENT, EventKind.HS): (Transition.SD_W, False),
    (Mode.SIT, EventKind.THR_DOWN): (Transition.S_W, False),
}


#: ICF-2 of the heel strike that ends an MHF's swing in ``stream``: switches neither walk
#: (W-SD 10.37) nor stair descent (SD-W 9.62).
NEUTRAL_ICF2 = 10.0


def stream(kinds: list[EventKind], values: list[float]) -> EventStream:
    """One event every 10 samples from sample 10, in a trial 20 samples longer.

    Each MHF is followed on its sample by the heel strike that ends its swing (ICF-2
    ``NEUTRAL_ICF2``), since the FSM judges an MHF at that heel strike only.
    """
    n = len(kinds)
    index = np.arange(1, n + 1, dtype=np.int64) * 10
    rows = [
        row
        for k, kind, value in zip(index.tolist(), kinds, values, strict=True)
        for row in (
            [(k, kind, value), (k, EventKind.HS, NEUTRAL_ICF2)]
            if kind is EventKind.MHF
            else [(k, kind, value)]
        )
    ]
    return event_stream(
        [r[0] for r in rows], [r[1] for r in rows], [r[2] for r in rows], n_samples=10 * n + 20
    )


@pytest.mark.parametrize(
    ("state", "kind", "side"),
    list(itertools.product(MODES, EventKind, ("above", "below", "equal"))),
)
def test_every_state_event_and_side(state: Mode, kind: EventKind, side: str) -> None:
    rule = EXPECTED.get((state, kind))
    # Value relative to the rule's threshold (or to 0 when the pair has no rule).
    threshold = TH[rule[0]] if rule else 0.0
    value = {"above": threshold + 1.0, "below": threshold - 1.0, "equal": threshold}[side]
    timeline = replay(stream([kind], [value]), TH, initial=state)
    fires = rule is not None and ((side == "above") if rule[1] else (side == "below"))
    if fires:
        assert rule is not None
        assert timeline.switches() == [(10, state, rule[0].target)]
    else:
        assert timeline.switches() == []
        assert list(timeline.modes) == [state.code]


def test_extreme_values_outside_rules_never_switch() -> None:
    # Events with no rule in a state do nothing whatever their value.
    for state in MODES:
        for kind in EventKind:
            if (state, kind) in EXPECTED:
                continue
            for value in (-1e9, 1e9):
                assert replay(stream([kind], [value]), TH, initial=state).switches() == []


def test_nan_icf2_never_switches() -> None:
    assert replay(stream([EventKind.HS], [np.nan]), TH).switches() == []
    timeline = replay(stream([EventKind.HS], [np.nan]), TH, initial=Mode.STAIR_DESCENT)
    assert timeline.switches() == []


def test_round_trip_sequence_and_per_sample_expansion() -> None:
    kinds = [EventKind.MHF, EventKind.MHF, EventKind.HS, EventKind.HS, EventKind.THR_UP]
    values = [55.0, 27.0, 15.0, 2.0, 40.0]
    tl = replay(stream(kinds, values), TH)
    assert [(a, b) for _, a, b in tl.switches()] == [
        (Mode.WALK, Mode.STAIR_ASCENT),
        (Mode.STAIR_ASCENT, Mode.WALK),
        (Mode.WALK, Mode.STAIR_DESCENT),
        (Mode.STAIR_DESCENT, Mode.WALK),
        (Mode.WALK, Mode.SIT),
    ]
    per_sample = tl.mode_per_sample()
    assert len(per_sample) == tl.n_samples
    assert per_sample[9] == Mode.WALK.code
    assert per_sample[10] == Mode.STAIR_ASCENT.code
    assert per_sample[19] == Mode.STAIR_ASCENT.code
    assert per_sample[20] == Mode.WALK.code
    assert per_sample[-1] == Mode.SIT.code


def test_two_switches_on_one_sample_keep_the_last() -> None:
    ev = event_stream([5, 5], [EventKind.MHF, EventKind.HS], [60.0, 20.0], n_samples=10)
    # MHF 60 → stair ascent, then the HS rule of stair ascent does not exist: one switch.
    assert [(k, b) for k, _, b in replay(ev, TH).switches()] == [(5, Mode.STAIR_ASCENT)]


def test_two_switches_on_one_sample_show_the_later_state() -> None:
    # MHF 60 (walk → stair ascent) and MHF 27 on the same sample is impossible for one
    # detector, so use HS then MHF: walk →(HS 15)→ stair descent, and stair descent has no
    # MHF rule, so build walk →(MHF 60)→ SA →(MHF 27 same sample)→ walk: no net switch.
    ev = event_stream([5, 5], [EventKind.MHF, EventKind.MHF], [60.0, 27.0], n_samples=10)
    assert replay(ev, TH).switches() == []
    ev = event_stream(
        [5, 5, 5],
        [EventKind.MHF, EventKind.MHF, EventKind.THR_UP],
        [60.0, 27.0, 40.0],
        n_samples=10,
    )
    tl = replay(ev, TH)
    assert tl.switches() == [(5, Mode.WALK, Mode.SIT)]
    assert tl.mode_per_sample().tolist() == [Mode.WALK.code] * 5 + [Mode.SIT.code] * 5


def test_an_mhf_is_judged_at_the_heel_strike_that_pairs_with_it_or_never() -> None:
    mhf, hs, up = EventKind.MHF, EventKind.HS, EventKind.THR_UP
    # A swing: MHF 60 at sample 5, its heel strike (ICF-2 2°) at 9: stair ascent from 9.
    ev = event_stream([5, 9], [mhf, hs], [60.0, 2.0], n_samples=20)
    assert replay(ev, TH).switches() == [(9, Mode.WALK, Mode.STAIR_ASCENT)]
    # A seated peak: no heel strike pairs with it (NaN ICF-2, or none at all): never judged.
    for kinds, values in (([mhf, hs], [88.0, np.nan]), ([mhf, up], [88.0, 0.0]), ([mhf], [88.0])):
        ev = event_stream([5, 9][: len(kinds)], kinds, values, n_samples=20)
        assert replay(ev, TH).switches() == []
    # Of two MHFs before one heel strike, the later is its swing's (the one ICF-2 pairs with).
    ev = event_stream([3, 6, 9], [mhf, mhf, hs], [60.0, 27.0, 2.0], n_samples=20)
    assert replay(ev, TH).switches() == []
    ev = event_stream([3, 6, 9], [mhf, mhf, hs], [27.0, 60.0, 2.0], n_samples=20)
    assert replay(ev, TH).switches() == [(9, Mode.WALK, Mode.STAIR_ASCENT)]
