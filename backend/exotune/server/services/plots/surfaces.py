"""A tuning job's objective surfaces: GSA's J grid, BO's surrogate mean and acquisition."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots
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
from ..jobs import ALL_PAIRS, get_job, job_trials, observations
from ..threshold_sets import base_thresholds
from .common import ACCENT, Figure, FloatArray, add_note, figure_json, laid_out, unit
from .jobs import SOURCE_NAMES, SOURCE_SYMBOLS, job_title, refuse_sba, stored_observations

SURROGATE_GRID_N = 50


def job_surrogate(session: Session, *, job_id: int, grid_n: int = SURROGATE_GRID_N) -> Figure:
    """BO: surrogate mean and acquisition with the samples in order, beside GSA's J grid."""
    job = get_job(session, job_id=job_id)
    refuse_sba(job, "surface")
    if job.pair == ALL_PAIRS:
        # Imported here: the multi-pair figure is built from this module's parts.
        from .pair_surfaces import job_surrogate_pairs

        return job_surrogate_pairs(session, job=job, grid_n=grid_n)
    pair = Pair.parse(job.pair)
    stored = stored_observations(observations(session, job_id=job.id))
    proposed = _proposed(job, pair)
    meta = {"job_id": job.id, "method": job.method, "pair": pair.value, "status": job.status}
    if job.method == "gsa":
        points = [(o.x[0], o.x[1], o.y) for o in stored]
        title = f"J on the grid over Ω ({job_title(job)}, {len(stored)} evaluations)"
        return grid_figure(pair, points, proposed, title=title, meta=meta)
    if not stored:
        raise ConflictError(
            f"Tuning job {job.id} has no evaluations yet: the surrogate needs at least one."
        )
    # predict() refits the GP on all observations, so the surface depends on them only;
    # passed as warm-start points they are replayed without skopt's acquisition search
    # after every tell (a third of the time of a faithful replay, the same surface).
    config = BoConfig(
        pair,
        iterations=max(int(job.params.get("iterations", 30)), len(stored)),
        seed=int(job.params.get("seed", 0)),
    )
    state = BoState(config, tuple((o.x, o.source) for o in stored), tuple(stored))
    try:
        surrogate = surrogate_grid(state, n=grid_n)
    except TuningError as exc:  # e.g. a stored point outside Ω
        message = f"The surrogate of tuning job {job.id} cannot be rebuilt: {exc}."
        raise ConflictError(message) from None
    grid, problem = _grid_on_training_trials(session, job=job, pair=pair)
    meta |= {"kappa": config.kappa, "grid_note": problem}
    title = f"BO surrogate and acquisition vs the J grid ({job_title(job)})"
    return surrogate_figure(pair, surrogate, stored, grid, proposed, title=title, meta=meta)


def _proposed(job: TuningJobRow, pair: Pair) -> tuple[float, float] | None:
    if not job.result:
        return None
    go_t, back = pair.transitions
    values = job.result["thresholds"]["thresholds"]
    return float(values[go_t.value]), float(values[back.value])


def _grid_on_training_trials(
    session: Session, *, job: TuningJobRow, pair: Pair, base: ThresholdSet | None = None
) -> tuple[list[tuple[float, float, float]] | None, str | None]:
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


def _grid_z(
    pair: Pair, points: Sequence[tuple[float, float, float]]
) -> tuple[FloatArray, FloatArray]:
    """The grid axis and J[i_y, i_x] (nan where not evaluated) from (x, y, J) points."""
    axis = grid_axis(pair)
    z = np.full((len(axis), len(axis)), np.nan)
    step, low = GRID_STEP[pair], float(axis[0])
    for x, y, j in points:
        z[round((y - low) / step), round((x - low) / step)] = j
    return axis, z


def _pair_axes(fig: go.Figure, pair: Pair, col: int, row: int = 1) -> None:
    go_t, back = pair.transitions
    fig.update_xaxes(title_text=f"{go_t.value} threshold ({unit(go_t)})", row=row, col=col)
    fig.update_yaxes(title_text=f"{back.value} threshold ({unit(back)})", row=row, col=col)


def _point_marks(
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


def _grid_heatmap(
    fig: go.Figure,
    pair: Pair,
    points: Sequence[tuple[float, float, float]],
    *,
    row: int = 1,
    name: str = "J (grid)",
    **colour: Any,
) -> None:
    """J on the grid (empty where not evaluated) and its minimum, in the row's first panel."""
    axis, z = _grid_z(pair, points)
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


def grid_figure(
    pair: Pair,
    points: Sequence[tuple[float, float, float]],
    proposed: tuple[float, float] | None,
    *,
    title: str,
    meta: dict[str, Any],
) -> Figure:
    """The J heatmap of a grid search (cells not evaluated yet are empty)."""
    fig = make_subplots(rows=1, cols=1)
    _grid_heatmap(fig, pair, points, colorscale="Viridis", colorbar={"title": {"text": "J"}})
    _point_marks(fig, 1, [], proposed, first=True)
    _pair_axes(fig, pair, 1)
    if not points:
        add_note(fig, "no grid points evaluated yet")
    # The legend goes below, as in the surrogate figure: on the right it covers the colour bar.
    legend = {"orientation": "h", "y": -0.2}
    return figure_json(laid_out(fig, title, meta, height=560, legend=legend))


def surrogate_figure(
    pair: Pair,
    surrogate: SurrogateGrid,
    samples: Sequence[Observation],
    grid: Sequence[tuple[float, float, float]] | None,
    proposed: tuple[float, float] | None,
    *,
    title: str,
    meta: dict[str, Any],
) -> Figure:
    """Three panels: J on the grid (GSA), the GP's mean of J, and the LCB acquisition.

    The grid and the mean share one colour scale (both are J); the acquisition has its own.
    """
    titles = (
        "J on the grid (GSA, training trials)",
        "surrogate mean of J (GP)",
        "acquisition: mean − κ·std (LCB)",
    )
    fig = make_subplots(rows=1, cols=3, subplot_titles=titles, horizontal_spacing=0.09)
    if grid is not None:
        _grid_heatmap(fig, pair, grid, coloraxis="coloraxis")
    else:
        add_note(fig, f"no grid: {meta.get('grid_note')}", "x domain", "y domain")
    for col, name, values, axis_name in (
        (2, "surrogate mean", surrogate.mean, "coloraxis"),
        (3, "acquisition", surrogate.acquisition, "coloraxis2"),
    ):
        fig.add_heatmap(
            x=finite_list(surrogate.grid_x),
            y=finite_list(surrogate.grid_y),
            z=[finite_list(r) for r in values],
            name=name,
            coloraxis=axis_name,
            row=1,
            col=col,
        )
    for col in (1, 2, 3):
        _point_marks(fig, col, samples, proposed, first=col == 1)
        _pair_axes(fig, pair, col)
    x2_end = fig.layout.xaxis2.domain[1]
    return figure_json(
        laid_out(
            fig,
            title,
            meta,
            height=520,
            coloraxis={
                "colorscale": "Viridis",
                "colorbar": {
                    "title": {"text": "J"},
                    "x": x2_end + 0.005,
                    "xanchor": "left",
                    "thickness": 12,
                },
            },
            coloraxis2={
                "colorscale": "Cividis",
                "colorbar": {
                    "title": {"text": "LCB"},
                    "x": 1.0,
                    "xanchor": "left",
                    "thickness": 12,
                },
            },
            legend={"orientation": "h", "y": -0.2},
        )
    )
