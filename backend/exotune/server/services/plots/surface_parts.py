"""The parts both surface figures (one pair: surfaces.py, every pair: pair_surfaces.py) use.

The data: a job's proposal, GSA's J on the job's training trials, the GP surrogate rebuilt
from stored samples. The figure pieces: a pair's axes, the J heatmap with its minimum, the
BO samples in order. The report (``report/evidence.py``) reads the proposal and the J grid
from here too, so that it and the dashboard's figures agree.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import plotly.graph_objects as go
from sqlalchemy.orm import Session

from ....core.tuning import (
    GRID_STEP,
    BoConfig,
    BoState,
    Observation,
    SurrogateGrid,
    TuningError,
    grid_axis,
    surrogate_grid,
    tune,
)
from ....core.types import Pair, ThresholdSet
from ...db.models import SubjectRow, TuningJobRow
from ...errors import ConflictError
from ...serialization import finite_list
from ..jobs import job_trials
from ..threshold_sets import base_thresholds
from .common import ACCENT, FloatArray, unit
from .jobs import SOURCE_NAMES, SOURCE_SYMBOLS

Points = list[tuple[float, float, float]]


def job_proposal(job: TuningJobRow, pair: Pair) -> tuple[float, float] | None:
    """The pair's two thresholds in the job's result (None before it has one)."""
    if not job.result:
        return None
    go_t, back = pair.transitions
    values = job.result["thresholds"]["thresholds"]
    return float(values[go_t.value]), float(values[back.value])


def grid_on_training_trials(
    session: Session, *, job: TuningJobRow, pair: Pair, base: ThresholdSet | None = None
) -> tuple[Points | None, str | None]:
    """GSA's J on the job's training trials (as the runner selects them), or why not.

    ``base`` gives the other pairs' thresholds (default: the job's result, else the
    subject's current set).
    """
    subject = session.get_one(SubjectRow, job.subject_id)
    if base is None:
        base = (
            ThresholdSet.from_dict(job.result["thresholds"])
            if job.result
            else base_thresholds(session, subject=subject)
        )
    try:
        chosen = job_trials(session, job=job)
        result = tune(
            "gsa",
            pair,
            chosen.trials,
            base,
            train=chosen.train,
            eval=chosen.eval,
            objective=(job.result or {}).get("objective", "guarded"),
        )
    except ValueError as exc:  # TuningError, or a trial that cannot be processed (flat GRF)
        return None, str(exc)
    rows = result.trace
    return [(r["thresholds"][0], r["thresholds"][1], r["j"]) for r in rows], None


def require_evaluations(job: TuningJobRow, n: int) -> None:
    """Refuse (409) a surrogate of a job without evaluations."""
    if not n:
        raise ConflictError(
            f"Tuning job {job.id} has no evaluations yet: the surrogate needs at least one."
        )


def rebuilt_surrogate(
    job: TuningJobRow, pair: Pair, samples: Sequence[Observation], *, grid_n: int, named: str = ""
) -> tuple[SurrogateGrid, float]:
    """The GP's mean and acquisition on a ``grid_n``² grid after ``samples``, and its κ.

    ``named`` follows the job in the error (e.g. " (W-SD/SD-W)"): a stored point outside
    Ω makes the surrogate impossible to rebuild (409).
    """
    # predict() refits the GP on all observations, so the surface depends on them only;
    # passed as warm-start points they are replayed without skopt's acquisition search
    # after every tell (a third of the time of a faithful replay, the same surface).
    config = BoConfig(
        pair,
        iterations=max(int(job.params.get("iterations", 30)), len(samples)),
        seed=int(job.params.get("seed", 0)),
    )
    state = BoState(config, tuple((o.x, o.source) for o in samples), tuple(samples))
    try:
        return surrogate_grid(state, n=grid_n), config.kappa
    except TuningError as exc:
        message = f"The surrogate of tuning job {job.id}{named} cannot be rebuilt: {exc}."
        raise ConflictError(message) from None


def grid_z(
    pair: Pair, points: Sequence[tuple[float, float, float]]
) -> tuple[FloatArray, FloatArray]:
    """The grid axis and J[i_y, i_x] (nan where not evaluated) from (x, y, J) points."""
    axis = grid_axis(pair)
    z = np.full((len(axis), len(axis)), np.nan)
    step, low = GRID_STEP[pair], float(axis[0])
    for x, y, j in points:
        z[round((y - low) / step), round((x - low) / step)] = j
    return axis, z


def pair_axes(fig: go.Figure, pair: Pair, col: int, row: int = 1) -> None:
    go_t, back = pair.transitions
    fig.update_xaxes(title_text=f"{go_t.value} threshold ({unit(go_t)})", row=row, col=col)
    fig.update_yaxes(title_text=f"{back.value} threshold ({unit(back)})", row=row, col=col)


def point_marks(
    fig: go.Figure,
    col: int,
    samples: Sequence[Observation],
    proposed: tuple[float, float] | None,
    *,
    first: bool,
    row: int = 1,
) -> None:
    """The BO samples in order (numbered, joined), the lowest J and the proposed thresholds."""
    if samples:
        fig.add_scatter(
            x=[o.x[0] for o in samples],
            y=[o.x[1] for o in samples],
            name="BO samples, in order",
            mode="lines+markers+text",
            text=[str(k) for k in range(1, len(samples) + 1)],
            textposition="top center",
            textfont={"size": 9, "color": "white"},
            line={"color": "white", "width": 1},
            marker={
                "color": "white",
                "size": 7,
                "symbol": [SOURCE_SYMBOLS.get(o.source, "circle") for o in samples],
                "line": {"color": "black", "width": 1},
            },
            legendgroup="samples",
            showlegend=first,
            hovertext=[
                f"#{k} ({SOURCE_NAMES.get(o.source, o.source)}): "
                f"{o.x[0]:.3g}, {o.x[1]:.3g} → J {o.y:.4g}"
                for k, o in enumerate(samples, start=1)
            ],
            hoverinfo="text",
            row=row,
            col=col,
        )
        best = min(samples, key=lambda o: o.y)
        fig.add_scatter(
            x=[best.x[0]],
            y=[best.x[1]],
            name="lowest J of BO",
            mode="markers",
            marker={"symbol": "star", "size": 15, "color": "#F0E442", "line": {"width": 1}},
            legendgroup="best",
            showlegend=first,
            row=row,
            col=col,
        )
    if proposed is not None:
        fig.add_scatter(
            x=[proposed[0]],
            y=[proposed[1]],
            name="proposed thresholds",
            mode="markers",
            marker={"symbol": "diamond", "size": 13, "color": ACCENT, "line": {"width": 1}},
            legendgroup="proposed",
            showlegend=first,
            row=row,
            col=col,
        )


def _grid_minimum(fig: go.Figure, axis: FloatArray, z: FloatArray, col: int, row: int = 1) -> None:
    if not np.isfinite(z).any():
        return
    i_y, i_x = np.unravel_index(int(np.nanargmin(z)), z.shape)
    fig.add_scatter(
        x=[float(axis[i_x])],
        y=[float(axis[i_y])],
        name="grid minimum",
        mode="markers",
        marker={"symbol": "x", "size": 12, "color": "white", "line": {"width": 1}},
        hovertext=f"grid minimum J {z[i_y, i_x]:.4g}",
        hoverinfo="text",
        **({} if row == 1 else {"showlegend": False}),  # one legend entry for all rows
        row=row,
        col=col,
    )


def grid_heatmap(
    fig: go.Figure,
    pair: Pair,
    points: Sequence[tuple[float, float, float]],
    *,
    row: int = 1,
    name: str = "J (grid)",
    **colour: Any,
) -> None:
    """J on the grid (empty where not evaluated) and its minimum, in the row's first panel."""
    axis, z = grid_z(pair, points)
    fig.add_heatmap(
        x=finite_list(axis),
        y=finite_list(axis),
        z=[finite_list(r) for r in z],
        name=name,
        row=row,
        col=1,
        **colour,
    )
    _grid_minimum(fig, axis, z, 1, row)
