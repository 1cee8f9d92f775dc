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
from .jobs import SOURCE_NAMES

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
    """Name a panel's axes by the pair's thresholds; the y axis only in the row's first panel.

    The panels of a row share their y axis; a title on each collided with the colour bar of
    the panel to its left (issue 20 #7).
    """
    go_t, back = pair.transitions
    fig.update_xaxes(title_text=f"{go_t.value} threshold ({unit(go_t)})", row=row, col=col)
    if col == 1:
        fig.update_yaxes(title_text=f"{back.value} threshold ({unit(back)})", row=row, col=col)


#: The number beside each sample: white with a dark halo, legible on every colour of the map.
SAMPLE_NUMBER_FONT = {"size": 10, "color": "white", "shadow": "0 0 2px black, 0 0 2px black"}
#: A sample's marker on the maps, by source: the shapes of the convergence figure, "open"
#: ones white-filled (a white outline alone vanishes from the legend's white background).
SAMPLE_MARKERS: dict[str, dict[str, Any]] = {
    "current": {"symbol": "square", "color": "white"},
    "sba": {"symbol": "triangle-up", "color": "white"},  # not a diamond: that is the proposal
    "initial": {"symbol": "circle", "color": "white"},
    "model": {"symbol": "circle", "color": "black", "line": {"color": "white", "width": 1}},
    "manual": {"symbol": "cross", "color": "white"},
    "earlier": {"symbol": "triangle-down", "color": "white"},
}
BEST_STAR = {"symbol": "star", "size": 15, "color": "#F0E442", "line": {"width": 1}}
#: Hollow and larger than the star: the proposal is often BO's best point, and both must show.
PROPOSED_DIAMOND = {"symbol": "diamond-open", "size": 22, "color": ACCENT, "line": {"width": 3}}


def point_marks(
    fig: go.Figure,
    col: int,
    samples: Sequence[Observation],
    proposed: tuple[float, float] | None,
    *,
    first: bool,
    row: int = 1,
) -> None:
    """The BO samples (numbered in order), the proposed thresholds and the lowest J.

    The samples are not joined: a line through them in order tangled across the map and
    said nothing that the numbers do not. One trace per source, so that each legend entry
    shows the marker drawn. The proposal goes under the star of BO's best point.
    """
    numbered = list(enumerate(samples, start=1))
    for source in dict.fromkeys(o.source for o in samples):
        mine = [(k, o) for k, o in numbered if o.source == source]
        fig.add_scatter(
            x=[o.x[0] for _, o in mine],
            y=[o.x[1] for _, o in mine],
            name=f"BO sample: {SOURCE_NAMES.get(source, source)}",
            mode="markers+text",
            text=[str(k) for k, _ in mine],
            textposition="top center",
            textfont=SAMPLE_NUMBER_FONT,
            marker={
                "size": 8,
                "line": {"color": "black", "width": 1},
                **SAMPLE_MARKERS.get(source, SAMPLE_MARKERS["initial"]),
            },
            legendgroup=f"samples: {source}",
            cliponaxis=False,  # a number above a sample on Ω's edge
            showlegend=first,
            hovertext=[
                f"#{k} ({SOURCE_NAMES.get(o.source, o.source)}): "
                f"{o.x[0]:.3g}, {o.x[1]:.3g} → J {o.y:.4g}"
                for k, o in mine
            ],
            hoverinfo="text",
            row=row,
            col=col,
        )
    if proposed is not None:
        fig.add_scatter(
            x=[proposed[0]],
            y=[proposed[1]],
            name="proposed thresholds",
            mode="markers",
            marker=PROPOSED_DIAMOND,
            legendgroup="proposed",
            showlegend=first,
            hovertext=f"proposed: {proposed[0]:.4g}, {proposed[1]:.4g}",
            hoverinfo="text",
            row=row,
            col=col,
        )
    if samples:
        best = min(samples, key=lambda o: o.y)
        fig.add_scatter(
            x=[best.x[0]],
            y=[best.x[1]],
            name="lowest J of BO",
            mode="markers",
            marker=BEST_STAR,
            legendgroup="best",
            showlegend=first,
            hovertext=f"lowest J of BO: {best.x[0]:.4g}, {best.x[1]:.4g} → J {best.y:.4g}",
            hoverinfo="text",
            row=row,
            col=col,
        )


#: The colour bars' titles: J has no unit (a weighted count of samples in a wrong mode).
J_BAR_TITLE = "J, tuning error (no unit)"
LCB_BAR_TITLE = "LCB = mean − κ·std (J, no unit)"


def colour_bar(x: float, text: str, **place: float) -> dict[str, Any]:
    """A slim colour bar at paper ``x`` (its left edge), titled along its side."""
    bar = {"title": {"text": text, "side": "right"}, "x": x, "xanchor": "left", "thickness": 12}
    return bar | place


def shared_j_range(
    grid: Sequence[tuple[float, float, float]] | None, mean: FloatArray | None
) -> dict[str, float]:
    """``cmin``/``cmax`` over the grid's J and the GP's mean: both panels read on one scale."""
    values = [j for _, _, j in grid or []] + ([] if mean is None else mean.ravel().tolist())
    finite = [float(v) for v in values if np.isfinite(v)]
    return {"cmin": min(finite), "cmax": max(finite)} if finite else {}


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
