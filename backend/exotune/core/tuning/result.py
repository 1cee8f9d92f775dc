"""The one result type every tuning method returns (and, from errors.py, the tuning error)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ..accuracy import AccuracyReport, report_dict
from ..types import DEFAULT_OBJECTIVE, Pair, ThresholdSet
from .errors import TuningError

__all__ = ["TuningError", "TuningResult", "trace_row"]

if TYPE_CHECKING:
    from ..verdict import Verdict


class PairNotTunable(TuningError):
    """This pair cannot be tuned on these trials, though other pairs may be.

    Raised when the training trials hold no labelled transition of the pair, or when
    statistics-based tuning cannot estimate the pair from them. A run of several pairs
    (``tune_pairs``) skips such a pair with a note; any other ``TuningError`` (unknown
    method, thresholds outside Ω, unlabelled trials, …) concerns every pair and ends it.
    """


@dataclass(frozen=True)
class TuningResult:
    """Outcome of one tuning run (SBA, BO or GSA) of one threshold pair.

    Attributes
    ----------
    method
        ``"sba"``, ``"bo"`` or ``"gsa"``.
    pair
        The tuned pair.
    thresholds
        All six thresholds; only the two of ``pair`` differ from the base set.
    before, after
        The base and the tuned thresholds on the unseen trials of the proof: the
        evaluation trials, or each trial with its leave-one-trial-out proposal.
    evaluations
        Objective evaluations the method used to choose the thresholds (SBA: 0).
    seconds
        Wall time of the search: building the objective plus the method itself
        (event detection and the before/after accuracy are not included).
    best_j
        Objective J of the chosen thresholds on the training trials.
    trace
        One dict per evaluation: ``iteration`` (1-based), ``thresholds`` (the pair's
        two values), ``j``, ``best_j`` and ``source`` (where the point came from).
    notes
        Plain-language remarks, e.g. why the SBA warm start was skipped.
    objective
        The variant of J that was minimized (``"strict"``, ``"guarded"`` or ``"paper"``).
    proof
        The verdict on unseen trials (:class:`~exotune.core.verdict.Verdict`): whether the
        proposal may be offered for signing, and why; None when tuning ran without a proof.
    """

    method: str
    pair: Pair
    thresholds: ThresholdSet
    before: AccuracyReport
    after: AccuracyReport
    evaluations: int
    seconds: float
    best_j: float
    trace: list[dict[str, Any]] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    objective: str = DEFAULT_OBJECTIVE
    proof: Verdict | None = None

    @property
    def pair_values(self) -> tuple[float, float]:
        """The tuned pair's two thresholds (walk → other, other → walk)."""
        go, back = self.pair.transitions
        return (self.thresholds[go], self.thresholds[back])

    def to_dict(self) -> dict[str, Any]:
        """Return the JSON shape of ``exotune tune --json`` (docs/cli.md); nan becomes None."""
        return {
            "method": self.method,
            "pair": self.pair.value,
            "thresholds": self.thresholds.to_dict(),
            "before": report_dict(self.before),
            "after": report_dict(self.after),
            "evaluations": int(self.evaluations),
            "seconds": float(self.seconds),
            "best_j": _json_float(self.best_j),
            "objective": self.objective,
            "proof": self.proof.to_dict() if self.proof is not None else None,
            "trace": [_json_trace(row) for row in self.trace],
            "notes": list(self.notes),
        }


def trace_row(
    iteration: int, values: tuple[float, float], j: float, best_j: float, source: str
) -> dict[str, Any]:
    """Build one trace entry with plain Python numbers."""
    return {
        "iteration": int(iteration),
        "thresholds": [float(values[0]), float(values[1])],
        "j": float(j),
        "best_j": float(best_j),
        "source": source,
    }


def _json_float(value: float) -> float | None:
    return None if not math.isfinite(value) else float(value)


def _json_trace(row: dict[str, Any]) -> dict[str, Any]:
    out = dict(row)
    for key in ("j", "best_j"):
        if key in out:
            out[key] = _json_float(float(out[key]))
    return out
