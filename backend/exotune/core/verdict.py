"""The verdict on a proposal, judged on trials it did not train on (ARCHITECTURE 2.9).

A proposal — tuned thresholds (:mod:`exotune.core.tuning.proof`) or a misalignment mapping
(:mod:`exotune.core.misalignment.proof`) — is offered for signing only when, on unseen
trials, it loses no detection of any transition, adds no false switch, adds no time in a
wrong mode, and changes something. What is not offered can still be approved, but only by a
clinician who names the regression it is approved despite (the server records that in the
signature's meaning and the audit log).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from .accuracy import AccuracyReport, feel_dict
from .types import TRANSITIONS

#: The unseen trials a proof can rest on. "labelled trials": every labelled trial of the
#: subject, for a proposal that trained on none of them (a manual or imported set). "live
#: trials": the trials of a personalization run's session that its candidate did not train
#: on (the shadow scoreboard, docs/personalization.md).
BASES = ("evaluation trials", "leave-one-trial-out", "labelled trials", "live trials", "none")
_WHERE = {
    "evaluation trials": "on the evaluation trials",
    "leave-one-trial-out": "on held-out trials (leave-one-trial-out)",
    "labelled trials": "on the subject's labelled trials",
    "live trials": "on the live trials it did not train on",
}
#: More time in a wrong mode than this (s, over all unseen trials) is a regression: about
#: one sample at 20 Hz, below what the FSM's own step granularity can change.
WRONG_MODE_TOLERANCE_S = 0.05


@dataclass(frozen=True)
class Verdict:
    """What a proposal does on trials it did not train on, and whether it may be offered.

    Attributes
    ----------
    basis
        ``"evaluation trials"``, ``"leave-one-trial-out"`` or ``"none"`` (no unseen trial).
    trials
        Names of the unseen trials (for leave-one-trial-out: every held-out trial).
    before, after
        The current and the proposed thresholds on those trials (leave-one-trial-out: each
        trial with the proposal of the fold that left it out, pooled).
    changed
        True when the proposal changes at least one threshold.
    regressions
        Each way the proposal is worse on the unseen trials, one phrase each.
    gains
        Each way it is better there.
    notes
        Remarks on the proof itself (e.g. folds that could not be run).
    what
        What the proposal changes, for the reason sentence: ``"threshold"`` or ``"angle"``
        (a misalignment mapping).
    """

    basis: str
    trials: tuple[str, ...]
    before: AccuracyReport
    after: AccuracyReport
    changed: bool
    regressions: tuple[str, ...] = ()
    gains: tuple[str, ...] = ()
    notes: tuple[str, ...] = field(default_factory=tuple)
    what: str = "threshold"

    @property
    def offered(self) -> bool:
        """True when the proposal may be offered for signing as is."""
        return self.changed and self.basis != "none" and not self.regressions and bool(self.gains)

    @property
    def reason(self) -> str:
        """One sentence: why it is offered, or why not."""
        if not self.changed:
            return f"Not offered: it changes no {self.what}."
        if self.basis == "none":
            return "Not offered: there is no unseen trial to prove it on (label more trials)."
        where = _WHERE[self.basis]
        if self.regressions:
            return f"Not offered: {where} it {_join(self.regressions)}."
        if not self.gains:
            return f"Not offered: {where} it changes nothing."
        return f"Offered: {where} it {_join(self.gains)}, and is worse in nothing."

    def to_dict(self) -> dict[str, Any]:
        """JSON shape (docs/cli.md ``tune --json``: ``proof``)."""
        return {
            "basis": self.basis,
            "trials": list(self.trials),
            "changed": self.changed,
            "offered": self.offered,
            "reason": self.reason,
            "regressions": list(self.regressions),
            "gains": list(self.gains),
            "notes": list(self.notes),
            "deltas": deltas(self.before, self.after),
            "before": feel_dict(self.before),
            "after": feel_dict(self.after),
        }


def judge(
    before: AccuracyReport,
    after: AccuracyReport,
    *,
    basis: str,
    trials: tuple[str, ...],
    changed: bool,
    notes: tuple[str, ...] = (),
    what: str = "threshold",
) -> Verdict:
    """Compare the proposal with what is in use now, on the same unseen trials."""
    if basis not in BASES:
        raise ValueError(f"unknown proof basis {basis!r}")
    regressions: list[str] = []
    gains: list[str] = []
    cb, ca = before.counts(), after.counts()
    for t in TRANSITIONS:
        lost, won = cb[t].correct - ca[t].correct, ca[t].correct - cb[t].correct
        if lost > 0:
            regressions.append(f"loses {lost} of {cb[t].total} {t.value} detection(s)")
        elif won > 0:
            gains.append(
                f"detects {won} more {t.value} ({cb[t].correct} → {ca[t].correct} of {ca[t].total})"
            )
    extra = after.n_false_switches - before.n_false_switches
    rates = _rates(before, after)
    if extra > 0:
        regressions.append(f"adds {extra} false switch(es){rates}")
    elif extra < 0:
        gains.append(f"makes {-extra} false switch(es) fewer{rates}")
    wrong = after.wrong_mode_s - before.wrong_mode_s
    spans = f" ({before.wrong_mode_s:.1f} → {after.wrong_mode_s:.1f} s)"
    if wrong > WRONG_MODE_TOLERANCE_S:
        regressions.append(f"adds {wrong:.1f} s in a wrong mode{spans}")
    elif wrong < -WRONG_MODE_TOLERANCE_S:
        gains.append(f"spends {-wrong:.1f} s less in a wrong mode{spans}")
    return Verdict(
        basis=basis,
        trials=trials,
        before=before,
        after=after,
        changed=changed,
        regressions=tuple(regressions),
        gains=tuple(gains),
        notes=notes,
        what=what,
    )


def deltas(before: AccuracyReport, after: AccuracyReport) -> dict[str, Any]:
    """Per transition the detections before/after, and the false-switch and wrong-mode figures."""
    cb, ca = before.counts(), after.counts()
    return {
        "transitions": {
            t.value: {
                "total": cb[t].total,
                "before": cb[t].correct,
                "after": ca[t].correct,
                "delta": ca[t].correct - cb[t].correct,
            }
            for t in TRANSITIONS
        },
        "false_switches": {
            "before": before.n_false_switches,
            "after": after.n_false_switches,
            "per_min_before": _finite(before.false_switches_per_min),
            "per_min_after": _finite(after.false_switches_per_min),
        },
        "wrong_mode_s": {"before": before.wrong_mode_s, "after": after.wrong_mode_s},
    }


def _rates(before: AccuracyReport, after: AccuracyReport) -> str:
    a, b = before.false_switches_per_min, after.false_switches_per_min
    if a != a or b != b:  # NaN: no labelled time
        return ""
    return f" ({a:.2f} → {b:.2f} per minute)"


def _finite(value: float) -> float | None:
    return None if value != value else float(value)


def _join(phrases: tuple[str, ...]) -> str:
    if len(phrases) == 1:
        return phrases[0]
    return ", ".join(phrases[:-1]) + " and " + phrases[-1]
