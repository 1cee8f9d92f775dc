"""Statistics-based tuning (SBA, paper eq. 5, ARCHITECTURE 2.5).

``TH_new = TH_tr · (mean(ICF_new) ± std(ICF_new)) / (mean(ICF_tr) ± std(ICF_tr))``
with ``+`` for lower-bounded transitions (the ICF must exceed the threshold:
W-S, W-SA, W-SD) and ``−`` for upper-bounded ones (S-W, SA-W, SD-W).
``ICF_new`` are the subject's ICF values at the cycles of its labelled transitions
(``icf_observations(...).positives``); ``TH_tr`` and ``ICF_tr`` are one training
population's thresholds and ICF statistics (:mod:`.population`). Eq. 5's value then goes
through a separate margin step (:mod:`.sba_margin`, exotune, not the paper): it must keep a
margin from the subject's own ICF values at its transitions and at steady state, or it is
moved to the largest-margin point between them, or the pair is refused. Every refusal is a
:class:`~.result.PairNotTunable`, so a run of several pairs tunes the others.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from ..pipeline import IcfObservations, ProcessedTrial, icf_observations
from ..types import Pair, Transition
from .population import IcfSummary, MeanStd, PopulationStats
from .result import PairNotTunable
from .sba_margin import MarginCheck, margin_step

#: Fewest transition cycles of one type a subject needs for a standard deviation.
MIN_CYCLES = 2
#: A denominator ``|mean ± std|`` at or below this fraction of ``|mean| + std`` is "zero".
RELATIVE_ZERO = 1e-6
#: The event whose ICF decides each transition (what a transition cycle must contain).
_EVENT_NAME = {
    Transition.W_S: "THR entry from below",
    Transition.S_W: "THR entry from above",
    Transition.W_SA: "MHF",
    Transition.SA_W: "MHF",
    Transition.W_SD: "heel-strike",
    Transition.SD_W: "heel-strike",
}


def sba_threshold(
    th_tr: float, new: MeanStd, tr: MeanStd, *, lower_bounded: bool, label: str = "threshold"
) -> float:
    """Apply eq. 5 to one threshold.

    Raises
    ------
    PairNotTunable
        When a statistic is not a finite number, the denominator is (relatively)
        zero, or numerator and denominator differ in sign (the threshold would
        change sign, i.e. the rule would be inverted).
    """
    sign = 1.0 if lower_bounded else -1.0
    values = (new.mean, new.std, tr.mean, tr.std)
    if not all(math.isfinite(v) for v in values):
        raise PairNotTunable(f"{label}: the ICF statistics are not all finite numbers")
    numerator = new.mean + sign * new.std
    denominator = tr.mean + sign * tr.std
    op = "+" if lower_bounded else "−"
    if abs(denominator) <= RELATIVE_ZERO * (abs(tr.mean) + abs(tr.std)):
        raise PairNotTunable(
            f"{label}: the population's mean {op} std is {denominator:.3g}, about zero, "
            "so the statistics-based formula cannot scale this threshold"
        )
    if numerator * denominator < 0:
        raise PairNotTunable(
            f"{label}: the subject's mean {op} std ({numerator:.3g}) and the population's "
            f"({denominator:.3g}) have opposite signs; scaling would invert the threshold"
        )
    return th_tr * numerator / denominator


@dataclass(frozen=True)
class SbaEstimate:
    """The SBA thresholds of one pair, the subject statistics they came from, and remarks.

    ``values`` are what SBA proposes: eq. 5's values after the margin step (``formula``
    without it). ``margins`` holds each threshold's margin check (empty without the step);
    ``notes`` says what the step did, one sentence per threshold.
    """

    pair: Pair
    values: tuple[float, float]
    subject: Mapping[Transition, IcfSummary]
    notes: tuple[str, ...] = ()
    formula: tuple[float, float] | None = None
    margins: tuple[MarginCheck, ...] = ()


def subject_summary(trials: Sequence[ProcessedTrial], transition: Transition) -> IcfSummary:
    """``ICF_new`` of eq. 5: the subject's ICF at the cycles of its labelled transitions.

    Raises
    ------
    PairNotTunable
        Fewer than ``MIN_CYCLES`` transition cycles: the message says how many labelled
        transitions the trials hold and which of them had no event of the ICF's kind.
    """
    return _summary_of(icf_observations(trials, transition))


def _summary_of(obs: IcfObservations) -> IcfSummary:
    """:func:`subject_summary` of observations already collected."""
    transition = obs.transition
    summary = IcfSummary.of(obs.positives)
    if summary.n >= MIN_CYCLES:
        return summary
    name = transition.value
    need = f"statistics-based tuning needs the ICF of at least {MIN_CYCLES} to take a std"
    if obs.labelled < MIN_CYCLES:
        raise PairNotTunable(
            f"{name}: the training trials hold {obs.labelled} labelled {name} "
            f"transition(s); {need}: label or add trials with more {name} transitions"
        )
    kind = _EVENT_NAME[transition]
    missed = ", ".join(f"{u.trial} at {u.time_s:.2f} s" for u in obs.unmatched)
    raise PairNotTunable(
        f"{name}: of {obs.labelled} labelled {name} transitions, {len(obs.unmatched)} have no "
        f"{kind} event between their label and the next ({missed}), so only {summary.n} "
        f"transition cycle(s) remain; {need}"
    )


def sba_estimate(
    trials: Sequence[ProcessedTrial],
    pair: Pair,
    population: PopulationStats,
    *,
    margin: bool = True,
) -> SbaEstimate:
    """Scale the population's trained thresholds with eq. 5 from the subject's labelled trials.

    Parameters
    ----------
    trials
        The subject's labelled trials (training trials).
    pair
        The pair to tune.
    population
        ``ICF_tr`` statistics per transition and the thresholds ``TH_tr`` trained on the
        same population (:meth:`PopulationStats.training_threshold`).
    margin
        Run the margin step (:func:`~.sba_margin.margin_step`) on eq. 5's values (default).
        Without it, ``values`` are eq. 5's own (BO's warm start uses them: BO's search and
        robust centre judge margins with J).

    Notes
    -----
    ``ICF_new`` is taken at the cycles of the subject's *labelled* transitions
    (:func:`subject_summary`), whatever the current thresholds detect, so a subject
    the defaults fail still gets an estimate. ``TH_tr`` is the population's trained
    threshold, never the subject's current one (scaling the current set would compound
    on every re-run: 10.37 → 4.42 → 1.88 for W-SD in a review), nor Table I unless the
    population could not train it (then ``notes`` says so): eq. 5 divides by the
    population's ICF statistics, so its threshold must be that population's too
    (Table I over the simulated population's statistics sent SA-W above 55° and out of
    Ω for many simulated subjects; docs/architecture.md 2.5 has the numbers).

    Raises
    ------
    PairNotTunable
        Fewer than ``MIN_CYCLES`` transition cycles of a transition, missing or
        degenerate statistics (see :func:`sba_threshold`), or a result outside Ω:
        only thresholds inside the search space may be proposed to a device, so
        the estimate is refused rather than clipped to an edge of Ω that the formula
        did not give; or, with ``margin``, no threshold that keeps a margin from the
        subject's own transition and steady-state ICF values.
    """
    low, high = pair.bounds_deg
    formula: list[float] = []
    subject: dict[Transition, IcfSummary] = {}
    notes: list[str] = []
    observations: list[IcfObservations] = []
    for transition in pair.transitions:
        obs = icf_observations(trials, transition)
        new = _summary_of(obs)
        subject[transition] = new
        tr = population.stats.get(transition)
        if tr is None:
            raise PairNotTunable(f"{transition.value}: no population ICF statistics")
        th_tr = population.training_threshold(transition)
        value = sba_threshold(
            th_tr, new, tr, lower_bounded=transition.lower_bounded, label=transition.value
        )
        if not low <= value <= high:
            raise PairNotTunable(
                f"{transition.value}: the statistics-based threshold {value:.4g} lies outside "
                f"the search space [{low:g}, {high:g}]; it is not proposed"
            )
        if transition in population.untrained:
            notes.append(
                f"{transition.value}: TH_tr = {th_tr:.4g} is the Table I default, not trained "
                f"on the population of ICF_tr ({population.untrained[transition]})"
            )
        formula.append(value)
        observations.append(obs)
    eq5 = (formula[0], formula[1])
    if not margin:
        return SbaEstimate(pair, eq5, subject, tuple(notes), eq5)
    checks = tuple(margin_step(o, v) for o, v in zip(observations, formula, strict=True))
    notes += [c.note() for c in checks]
    values = (checks[0].value, checks[1].value)
    return SbaEstimate(pair, values, subject, tuple(notes), eq5, checks)
