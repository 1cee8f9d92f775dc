"""The tuning evidence: BO against the grid search, per pair, from the subject's finished jobs.

The data come from the dashboard's job figures (``services/plots/jobs.py`` and
``surface_parts.py``): the stored evaluations per pair, the proposal of a job's result and the
grid of J that a grid-search (GSA) job evaluated. No objective is recomputed here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from ...core.tuning import Observation
from ...core.types import Pair
from ..db.models import SubjectRow, ThresholdSetRow, TuningJobRow
from ..services.jobs import FINISHED, observations
from ..services.plots.common import FloatArray
from ..services.plots.jobs import observations_by_pair
from ..services.plots.surface_parts import grid_z, job_proposal

# The report reads the grid of J and a job's proposal from the surface figures' parts
# rather than copying them: the dashboard's surface figure and the report must agree.


@dataclass
class JobRun:
    """One finished job's evaluations of one pair and what it proposed there."""

    job_id: int
    method: str
    status: str
    evaluations: list[Observation]
    proposed: tuple[float, float] | None
    best_j: float | None

    @property
    def best_so_far(self) -> list[float]:
        """The lowest J after each evaluation."""
        best = np.minimum.accumulate(np.array([o.y for o in self.evaluations], dtype=float))
        return [float(v) for v in best]


@dataclass
class PairEvidence:
    """Everything the report compares for one pair: BO runs, grid runs, the grid of J."""

    pair: Pair
    bo: list[JobRun] = field(default_factory=list)
    grid: list[JobRun] = field(default_factory=list)
    grid_axis: FloatArray | None = None
    grid_j: FloatArray | None = None  # J[i_y, i_x] of the newest grid job, nan where missing


def _best_j(job: TuningJobRow, pair: Pair) -> float | None:
    result = job.result or {}
    value = (result.get("best_j_by_pair") or {}).get(pair.value, result.get("best_j"))
    return float(value) if isinstance(value, int | float) else None


def finished_jobs(session: Session, *, subject: SubjectRow) -> list[TuningJobRow]:
    """The subject's finished jobs, oldest first."""
    query = (
        select(TuningJobRow)
        .where(TuningJobRow.subject_id == subject.id, TuningJobRow.status.in_(FINISHED))
        .order_by(TuningJobRow.id)
    )
    return list(session.scalars(query))


def job_table(session: Session, jobs: list[TuningJobRow]) -> list[dict[str, Any]]:
    """One row per finished job: method, pair, evaluations, best J, accuracy, verdict, proposal."""
    sets = {
        row.tuning_job_id: row
        for row in session.scalars(
            select(ThresholdSetRow).where(
                ThresholdSetRow.tuning_job_id.in_([j.id for j in jobs] or [-1])
            )
        )
    }
    rows = []
    for job in jobs:
        result = job.result or {}
        proposal = sets.get(job.id)

        def overall(key: str, result: dict[str, Any] = result) -> float | None:
            value = ((result.get(key) or {}).get("overall") or {}).get("accuracy")
            return float(value) if isinstance(value, int | float) else None

        proof = result.get("proof") or {}
        deltas = proof.get("deltas") or {}
        rows.append(
            {
                "id": job.id,
                "method": job.method.upper(),
                "pair": job.pair,
                "status": job.status,
                "finished_at": job.finished_at,
                "evaluations": result.get("evaluations"),
                "best_j": result.get("best_j"),
                "before": overall("before"),
                "after": overall("after"),
                "proposal": None
                if proposal is None
                else {
                    "version": proposal.version,
                    "status": proposal.status,
                    "offered": proposal.metrics.get("offered"),  # None: no verdict
                },
                # A result that changes no threshold proposes none, and says so.
                "no_set": (result.get("threshold_set") or {}).get("message"),
                # what the user feels before → after, on the trials the verdict names
                "switches": deltas.get("false_switches"),
                "wrong_mode": deltas.get("wrong_mode_s"),
                "verdict": proof.get("reason"),
                "error": job.error,
            }
        )
    return rows


def evidence(session: Session, *, jobs: list[TuningJobRow]) -> list[PairEvidence]:
    """Per pair with a finished BO or grid job: the runs, and the newest grid job's J grid."""
    by_pair: dict[Pair, PairEvidence] = {}
    for job in jobs:
        if job.method not in ("bo", "gsa"):
            continue  # SBA evaluates no objective
        stored = observations_by_pair(job, observations(session, job_id=job.id))
        for pair, numbered in stored.items():
            if not numbered:
                continue
            run = JobRun(
                job.id,
                job.method,
                job.status,
                [o for _, o in numbered],
                job_proposal(job, pair),
                _best_j(job, pair),
            )
            found = by_pair.setdefault(pair, PairEvidence(pair))
            if job.method == "bo":
                found.bo.append(run)
                continue
            found.grid.append(run)
            points = [(o.x[0], o.x[1], o.y) for o in run.evaluations]
            try:
                found.grid_axis, found.grid_j = grid_z(pair, points)
            except IndexError:  # a stored point off today's grid: the convergence only
                found.grid_axis, found.grid_j = None, None
    return [by_pair[p] for p in Pair if p in by_pair]
