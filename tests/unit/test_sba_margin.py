"""SBA's margin step (``core/tuning/sba_margin.py``): kept, moved and refused, by hand.

The required margin is max(a quarter of the gap, the floor: 1° for ICF-1/ICF-2, 2 deg/s for
ICF-3); the gap runs from the subject's steady-state ICFs (Ω's border without any) to its
transition ICFs, clipped to Ω.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_sba import POPULATION, descent_trial

from exotune.core.pipeline import IcfObservations
from exotune.core.tuning import PairNotTunable, sba_estimate, tune
from exotune.core.tuning.sba_margin import icf_gap, margin_step
from exotune.core.types import ICF_OF, Pair, ThresholdSet, Transition


def observations(
    transition: Transition, positives: list[float], negatives: list[float]
) -> IcfObservations:
    return IcfObservations(
        transition,
        ICF_OF[transition],
        np.asarray(positives, dtype=np.float64),
        np.asarray(negatives, dtype=np.float64),
        labelled=len(positives),
    )


# W-SD (lower-bounded): walking ICF-2 at most 3°, descent steps at least 8° → gap (3, 8),
# required max(5 / 4, 1) = 1.25°.
W_SD = observations(Transition.W_SD, [8.0, 9.0], [2.0, 3.0])


def test_a_value_with_its_margin_is_kept() -> None:
    check = margin_step(W_SD, 5.5)
    assert check.action == "kept"
    assert check.value == 5.5
    assert check.gap == (3.0, 8.0)
    assert check.required == pytest.approx(1.25)
    assert check.margin == pytest.approx(2.5)
    assert check.note().endswith("keeps 2.5 deg from both ends (required 1.25): kept")


@pytest.mark.parametrize(
    "formula",
    [
        7.2,  # 0.8° from the lowest descent step: less than 1.25°
        8.5,  # inside the subject's own descent steps: misses the 8° one
        3.9,  # 0.9° above its walking steps
    ],
)
def test_a_value_without_its_margin_is_moved_to_the_gaps_centre(formula: float) -> None:
    check = margin_step(W_SD, formula)
    assert check.action == "moved"
    assert check.formula == formula
    assert check.value == pytest.approx(5.5)
    assert check.margin == pytest.approx(2.5)
    assert "moved to the gap's centre, 5.5 deg (2.5 deg from both ends)" in check.note()


def test_a_slow_sit_subjects_stand_up_threshold_is_moved_off_its_stand_ups() -> None:
    """eWalk seed 0 SIM-008: stand-ups at -26.6 and -8.71 deg/s, eq. 5's S-W -2.14 deg/s.

    Nothing while seated enters the band, so Ω's border (60 deg/s) closes the gap:
    (-8.71, 60), required 68.71 / 4 = 17.18; -2.14 keeps 6.57 → the centre, 25.645.
    """
    sw = observations(Transition.S_W, [-26.6, -8.71], [])
    assert icf_gap(Transition.S_W, sw.positives, sw.negatives) == (-8.71, 60.0, False)
    check = margin_step(sw, -2.14)
    assert check.required == pytest.approx(68.71 / 4)
    assert check.action == "moved"
    assert check.value == pytest.approx(25.645)
    assert "Ω's border (no steady-state value)" in check.note()


def test_a_typical_stand_up_threshold_is_kept() -> None:
    # Stand-ups at -50 and -45 deg/s; eq. 5 -4: 41 from -45, 64 from 60; required 105 / 4.
    check = margin_step(observations(Transition.S_W, [-50.0, -45.0], []), -4.0)
    assert check.action == "kept"
    assert check.margin == pytest.approx(41.0)


def test_the_gap_is_clipped_to_omega() -> None:
    # A misaligned subject's stair MHFs (70, 72°) lie above Ω = [30, 65]: gap (45, 65).
    wsa = observations(Transition.W_SA, [70.0, 72.0], [40.0, 45.0])
    check = margin_step(wsa, 50.0)
    assert check.gap == (45.0, 65.0)
    assert check.required == pytest.approx(5.0)
    assert check.action == "kept"  # exactly 5° from 45


def test_a_gap_narrower_than_twice_the_floor_is_refused() -> None:
    # Walking up to 3.5°, descent steps from 4.0°: 0.5° between them, the floor is 1°.
    narrow = observations(Transition.W_SD, [4.0, 6.0], [2.0, 3.5])
    with pytest.raises(PairNotTunable) as caught:
        margin_step(narrow, 3.8)
    message = str(caught.value)
    assert message.startswith(
        "W-SD: the subject's own ICF-2 is 4 to 6 deg at its first stair-descent steps and "
        "2 to 3.5 deg during level walking; only 0.5 deg lie between them, so no W-SD "
        "threshold keeps 1 deg from both"
    )
    assert "statistics-based tuning proposes nothing for W-SD/SD-W" in message


def test_overlapping_values_are_refused() -> None:
    # SA-W (upper-bounded): first level steps at 40, 47°, a stair MHF at 45°: no gap.
    overlap = observations(Transition.SA_W, [40.0, 47.0], [45.0, 52.0])
    assert icf_gap(Transition.SA_W, overlap.positives, overlap.negatives) == (47.0, 45.0, True)
    with pytest.raises(PairNotTunable, match="during stair ascent; these overlap"):
        margin_step(overlap, 43.0)


def test_the_estimate_keeps_eq_5_beside_what_the_step_made_of_it() -> None:
    """Descent steps at 7, 9° and first level steps at 1, 2°, no steady-state value.

    Eq. 5: W-SD 12 · (8 + 1.4142) / 16 = 7.061, which misses the 7° step: moved to the
    centre of (0, 7) = 3.5; SD-W 6 · (1.5 − 0.7071) / 2 = 2.379, 0.38° above the 2° step:
    moved to the centre of (2, 25) = 13.5.
    """
    trial = descent_trial(go_values=[7.0, 9.0], back_values=[1.0, 2.0])
    estimate = sba_estimate([trial], Pair.STAIR_DESCENT, POPULATION)
    assert estimate.formula == pytest.approx((12 * 9.414214 / 16, 6 * 0.792893 / 2), rel=1e-6)
    assert estimate.values == pytest.approx((3.5, 13.5))
    assert [c.action for c in estimate.margins] == ["moved", "moved"]
    assert [n.split(" margin check")[0] for n in estimate.notes] == ["W-SD", "SD-W"]
    raw = sba_estimate([trial], Pair.STAIR_DESCENT, POPULATION, margin=False)
    assert raw.values == estimate.formula
    assert raw.margins == ()


def test_tune_sba_proposes_the_moved_values_says_so_and_still_proves_them() -> None:
    base = ThresholdSet.default("ewalk")
    trials = [descent_trial([7.0, 9.0], [1.0, 2.0]), descent_trial([8.0, 8.5], [1.5, 1.0])]
    result = tune("sba", Pair.STAIR_DESCENT, trials, base, population=POPULATION)
    assert result.pair_values == pytest.approx((3.5, 13.5))  # gaps (0, 7) and (2, 25)
    assert sum("moved to the gap's centre" in n for n in result.notes) == 2
    assert result.proof is not None  # the do-no-harm rule and the proof still judge it


def test_a_pair_without_a_gap_is_not_tunable_by_sba() -> None:
    base = ThresholdSet.default("ewalk")
    # The second SD-W heel strike comes 1.5 s late, inside the next W-SD cycle: the subject's
    # W-SD values are 7 and 1°, and only 1° lies between 1° and Ω's border 0°.
    late = descent_trial(go_values=[7.0, 9.0], back_values=[1.0, 2.0], back_delay=150)
    with pytest.raises(PairNotTunable, match="only 1 deg lie between those and the edge"):
        sba_estimate([late], Pair.STAIR_DESCENT, POPULATION)
    other = descent_trial([8.0, 8.5], [1.5, 1.0])
    with pytest.raises(PairNotTunable, match="proposes nothing for W-SD/SD-W"):
        tune("sba", Pair.STAIR_DESCENT, [late, other], base, population=POPULATION)
