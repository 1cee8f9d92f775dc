"""A tuning job's objective surfaces: GSA's J grid, BO's surrogate mean and acquisition."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from plotly.subplots import make_subplots
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ....core.tuning import Observation, SurrogateGrid
from ....core.types import Pair
from ...db.models import BoObservationRow, TrialRow, TuningJobRow
from ...lru import Lru
from ...serialization import finite_list
from ..jobs import ALL_PAIRS, FINISHED, get_job, observations
from .common import Figure, add_note, axis_id, figure_json, laid_out
from .jobs import job_title, refuse_sba, stored_observations
from .pair_surfaces import job_surrogate_pairs
from .surface_parts import (
    J_BAR_TITLE,
    LCB_BAR_TITLE,
    colour_bar,
    grid_heatmap,
    grid_on_training_trials,
    job_proposal,
    pair_axes,
    point_marks,
    rebuilt_surrogate,
    require_evaluations,
    shared_j_range,
)

SURROGATE_GRID_N = 50
#: Finished jobs' figures kept: rebuilding BO's surrogate and J on a 50 × 50 grid of the
#: training trials took 5-13 s a visit (issue 20 #7); each figure is a few hundred kB.
CACHE_SIZE = 16

_cache: Lru[Figure] = Lru(CACHE_SIZE)


def _finished_key(session: Session, job: TuningJobRow, grid_n: int) -> tuple[Any, ...] | None:
    """What a finished job's figure depends on (None for a job still going: not kept)."""
    if job.status not in FINISHED:
        return None
    count = session.scalar(
        select(func.count()).select_from(BoObservationRow).where(BoObservationRow.job_id == job.id)
    )
    ids = [int(k) for k in job.label_revisions or {}]
    revisions = sorted(
        (int(i), int(r))
        for i, r in session.execute(
            select(TrialRow.id, TrialRow.label_revision).where(TrialRow.id.in_(ids))
        )
    )  # the J grid is computed on the training trials' current labels
    when = job.finished_at.isoformat() if job.finished_at else None
    url = str(session.get_bind().engine.url)
    return (url, job.id, job.status, when, count, tuple(revisions), grid_n)


def job_surrogate(session: Session, *, job_id: int, grid_n: int = SURROGATE_GRID_N) -> Figure:
    """BO: surrogate mean and acquisition with the samples in order, beside GSA's J grid.

    A finished job's figure is kept (``CACHE_SIZE``) until its trials' labels change.
    """
    job = get_job(session, job_id=job_id)
    refuse_sba(job, "surface")
    key = _finished_key(session, job, grid_n)
    found = None if key is None else _cache.get(key)
    if found is not None:
        return found
    figure = _job_surrogate(session, job=job, grid_n=grid_n)
    if key is not None:
        _cache.put(key, figure)
    return figure


def _job_surrogate(session: Session, *, job: TuningJobRow, grid_n: int) -> Figure:
    if job.pair == ALL_PAIRS:
        return job_surrogate_pairs(session, job=job, grid_n=grid_n)
    pair = Pair.parse(job.pair)
    stored = stored_observations(observations(session, job_id=job.id))
    proposed = job_proposal(job, pair)
    meta = {"job_id": job.id, "method": job.method, "pair": pair.value, "status": job.status}
    if job.method == "gsa":
        points = [(o.x[0], o.x[1], o.y) for o in stored]
        title = f"J on the grid over Ω ({job_title(job)}, {len(stored)} evaluations)"
        return grid_figure(pair, points, proposed, title=title, meta=meta)
    require_evaluations(job, len(stored))
    surrogate, kappa = rebuilt_surrogate(job, pair, stored, grid_n=grid_n)
    grid, problem = grid_on_training_trials(session, job=job, pair=pair)
    meta |= {"kappa": kappa, "grid_note": problem}
    title = f"BO surrogate and acquisition vs the J grid ({job_title(job)})"
    return surrogate_figure(pair, surrogate, stored, grid, proposed, title=title, meta=meta)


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
    bar = {"title": {"text": J_BAR_TITLE, "side": "right"}}
    grid_heatmap(fig, pair, points, colorscale="Viridis", colorbar=bar)
    point_marks(fig, 1, [], proposed, first=True)
    pair_axes(fig, pair, 1)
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

    Each panel has its colour bar at its right; the grid's and the mean's span one range
    (both are J), the acquisition has its own.
    """
    titles = (
        "J on the grid (GSA, training trials)",
        "surrogate mean of J (GP)",
        "acquisition: mean − κ·std (LCB)",
    )
    fig = make_subplots(rows=1, cols=3, subplot_titles=titles, horizontal_spacing=0.12)
    if grid is not None:
        grid_heatmap(fig, pair, grid, coloraxis="coloraxis3")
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
        point_marks(fig, col, samples, proposed, first=col == 1)
        pair_axes(fig, pair, col)
    j_range = shared_j_range(grid, surrogate.mean)
    ends = [fig.layout[f"xaxis{axis_id(col)}"].domain[1] for col in (1, 2)]
    layout = {
        "coloraxis": {"colorscale": "Viridis", "colorbar": colour_bar(ends[1] + 0.005, J_BAR_TITLE)}
        | j_range,
        "coloraxis2": {"colorscale": "Cividis", "colorbar": colour_bar(1.0, LCB_BAR_TITLE)},
    }
    if grid is not None:
        bar = colour_bar(ends[0] + 0.005, J_BAR_TITLE)
        layout["coloraxis3"] = {"colorscale": "Viridis", "colorbar": bar} | j_range
    legend = {"orientation": "h", "y": -0.2}
    return figure_json(laid_out(fig, title, meta, height=520, legend=legend, **layout))
