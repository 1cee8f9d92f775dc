"""SBA's margin step: eq. 5's threshold checked against the subject's own ICF values.

Eq. 5 scales a population's threshold by a ratio of means and standard deviations; it never
looks at where the subject's own values lie. A scaled threshold can therefore land inside
the spread of the subject's transition cycles (it then misses some of them) or next to its
steady-state cycles (it then fires during steady locomotion). This step (exotune, not the
paper) runs after eq. 5, on the training trials' ICF values (``pipeline.icf_observations``):

* **The gap.** Between the subject's transition ICFs (the positives: every training
  transition must stay on the threshold's detecting side) and its steady-state ICFs of the
  source mode (the negatives: none may reach the detecting side). Where the subject has no
  steady-state value on that side — the protocol has no steady THR-band entries, so ICF-3
  never has any — Ω's border closes the gap, as it does for the robust centre of BO and GSA
  (:mod:`.robust`). The gap is clipped to Ω.
* **The required margin.** A quarter of the gap (the bar the reference-gait checks hold the
  BO and GSA proposals to), and never below a floor under which a margin is lost in the
  sensor: :data:`MIN_MARGIN` (1° for the angle ICFs, three times the simulated encoder's
  largest noise sd of 0.3°; 2 deg/s for ICF-3).
* **Kept, moved or refused.** Eq. 5's value is kept when it keeps the required margin from
  both sides; otherwise it is moved to the gap's centre (the largest-margin point), when that
  centre keeps the floor; otherwise the pair is refused (:class:`~.result.PairNotTunable`),
  with a sentence that names the subject's movement.

Evidence (seeds 0 and 1, both exoskeletons, 100 simulated subjects, 600 eq. 5 thresholds;
docs/architecture.md 2.5): eq. 5 alone put 8 new-trial transition cycles on the wrong side
of the threshold and 280 new-trial steady-state cycles on the detecting side; with this step
none; 164 thresholds moved, 436 kept, none refused.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..pipeline import IcfObservations
from ..types import ICF, ICF_OF, Transition
from .result import PairNotTunable

#: The required margin is at least this fraction of the gap (a quarter: the middle half).
GAP_FRACTION = 0.25
#: Smallest margin worth the name, per ICF (deg; deg/s for ICF-3).
MIN_MARGIN = {ICF.MHF_ANGLE: 1.0, ICF.MHF_MINUS_HS: 1.0, ICF.THR_VELOCITY: 2.0}
#: The subject's movement at each transition and in its source mode, for the notes.
_MOVEMENT = {
    Transition.W_S: ("sit-downs", "level walking"),
    Transition.S_W: ("stand-ups", "sitting"),
    Transition.W_SA: ("first stair-ascent steps", "level walking"),
    Transition.SA_W: ("first level steps after stair ascent", "stair ascent"),
    Transition.W_SD: ("first stair-descent steps", "level walking"),
    Transition.SD_W: ("first level steps after stair descent", "stair descent"),
}


@dataclass(frozen=True)
class MarginCheck:
    """Eq. 5's value against the subject's own ICF values, and what the step made of it.

    Attributes
    ----------
    transition
        The transition whose threshold is checked.
    formula
        Eq. 5's value.
    value
        The value the step keeps (``formula``) or moves to (the gap's centre).
    action
        ``"kept"`` or ``"moved"`` (a refusal raises instead).
    gap
        ``(low, high)``: the interval between the subject's transition and steady-state ICF
        values (Ω's border where it has no steady-state value on that side), clipped to Ω.
    steady_from_data
        False when Ω's border, not a steady-state value, closes the gap.
    required
        The margin the value must keep from both ends of the gap.
    """

    transition: Transition
    formula: float
    value: float
    action: str
    gap: tuple[float, float]
    steady_from_data: bool
    required: float

    @property
    def margin(self) -> float:
        """Distance of ``value`` to the nearer end of the gap (negative outside it)."""
        low, high = self.gap
        return min(self.value - low, high - self.value)

    def note(self) -> str:
        """One sentence for the estimate's notes."""
        t = self.transition
        unit = _unit(t)
        moving, steady = _MOVEMENT[t]
        other = steady if self.steady_from_data else "Ω's border (no steady-state value)"
        low, high = self.gap
        gap = (
            f"the gap between the subject's own {ICF_OF[t].value} at its {moving} and at "
            f"{other} is {low:.4g} to {high:.4g} {unit}"
        )
        if self.action == "kept":
            return (
                f"{t.value} margin check: {gap}; eq. 5's {self.formula:.4g} {unit} keeps "
                f"{self.margin:.3g} {unit} from both ends (required {self.required:.3g}): kept"
            )
        eq5_margin = min(self.formula - low, high - self.formula)
        return (
            f"{t.value} margin check: {gap}; eq. 5's {self.formula:.4g} {unit} keeps only "
            f"{eq5_margin:.3g} {unit} (required {self.required:.3g}), so the threshold is "
            f"moved to the gap's centre, {self.value:.4g} {unit} ({self.margin:.3g} {unit} "
            "from both ends)"
        )


def _unit(transition: Transition) -> str:
    return "deg/s" if ICF_OF[transition] is ICF.THR_VELOCITY else "deg"


def icf_gap(
    transition: Transition, positives: np.ndarray, negatives: np.ndarray
) -> tuple[float, float, bool]:
    """``(low, high, steady_from_data)``: where a threshold separates the subject's ICFs.

    Lower-bounded transitions (the ICF must exceed the threshold) have their steady-state
    values below and their transition values above the gap; upper-bounded ones the reverse.
    The gap is clipped to Ω; without a steady-state value Ω's border closes it. ``low``
    above ``high`` means the subject's values overlap: no threshold separates them.
    """
    lo_omega, hi_omega = transition.pair.bounds_deg
    has_steady = bool(len(negatives))
    if transition.lower_bounded:
        low = float(np.max(negatives)) if has_steady else lo_omega
        high = float(np.min(positives))
    else:
        low = float(np.max(positives))
        high = float(np.min(negatives)) if has_steady else hi_omega
    return max(low, lo_omega), min(high, hi_omega), has_steady


def margin_step(observations: IcfObservations, formula: float) -> MarginCheck:
    """Keep eq. 5's ``formula`` when it keeps its margin, else move it to the gap's centre.

    Raises
    ------
    PairNotTunable
        When the subject's transition and steady-state values leave no gap with the
        floor's margin (:data:`MIN_MARGIN`) inside Ω.
    """
    t = observations.transition
    low, high, from_data = icf_gap(t, observations.positives, observations.negatives)
    floor = MIN_MARGIN[ICF_OF[t]]
    required = max(GAP_FRACTION * (high - low), floor)
    keeps = min(formula - low, high - formula) >= required

    def check(value: float, action: str) -> MarginCheck:
        return MarginCheck(t, formula, value, action, (low, high), from_data, required)

    if keeps:
        return check(formula, "kept")
    if (high - low) / 2 >= floor:
        return check((low + high) / 2, "moved")
    raise PairNotTunable(_refusal(t, observations, low, high, floor))


def _refusal(
    t: Transition, observations: IcfObservations, low: float, high: float, floor: float
) -> str:
    """Why no threshold keeps a margin: the subject's own values, in words."""
    unit = _unit(t)
    moving, steady = _MOVEMENT[t]
    pos = observations.positives
    seen = f"{ICF_OF[t].value} is {np.min(pos):.4g} to {np.max(pos):.4g} {unit} at its {moving}"
    if len(observations.negatives):
        neg = observations.negatives
        seen += f" and {np.min(neg):.4g} to {np.max(neg):.4g} {unit} during {steady}"
        other = "them"
    else:
        seen += f" and was not measured during {steady}"
        other = "those and the edge of the search space"
    if low >= high:
        between = "these overlap"
    else:
        between = f"only {high - low:.3g} {unit} lie between {other}"
    return (
        f"{t.value}: the subject's own {seen}; {between}, so no {t.value} threshold keeps "
        f"{floor:g} {unit} from both: statistics-based tuning proposes nothing for "
        f"{t.pair.value} (tune it with BO or GSA, or record more trials)"
    )
