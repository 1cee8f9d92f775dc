"""The objective surfaces of a job of pair "all": one row per pair, in the order they ran."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from plotly.subplots import make_subplots
from sqlalchemy.orm import Session

from ....core.tuning import Observation, SurrogateGrid
from ....core.types import Pair, ThresholdSet
from ...db.models import TuningJobRow
from ...serialization import finite_list
from ..jobs import observations
from .common import Figure, add_note, axis_id, figure_json, laid_out
from .jobs import job_title, observations_by_pair
from .surface_parts import (
    J_BAR_TITLE,
    LCB_BAR_TITLE,
    Points,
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

ROW_HEIGHT_PX = 380


def job_surrogate_pairs(session: Session, *, job: TuningJobRow, grid_n: int) -> Figure:
    """GSA: each pair's J grid. BO: per pair, its grid, surrogate mean and acquisition."""
    by_pair = observations_by_pair(job, observations(session, job_id=job.id))
    pairs = list(by_pair)
    samples = {p: [o for _, o in numbered] for p, numbered in by_pair.items()}
    proposed = {p: job_proposal(job, p) for p in pairs}
    meta: dict[str, Any] = {
        "job_id": job.id,
        "method": job.method,
        "pair": job.pair,
        "pairs": [p.value for p in pairs],
        "status": job.status,
    }
    n = sum(len(s) for s in samples.values())
    if job.method == "gsa":
        grids = {p: [(o.x[0], o.x[1], o.y) for o in samples[p]] for p in pairs}
        title = f"J on the grid over Ω, per pair ({job_title(job)}, {n} evaluations)"
        return pairs_grid_figure(grids, proposed, title=title, meta=meta)
    require_evaluations(job, n)
    # Each pair's grid is J with the other thresholds as that pair saw them: its own
    # result's set (only its two values differ from where it started, and the grid
    # replaces those two).
    started = {r["pair"]: r["thresholds"] for r in (job.result or {}).get("results", [])}
    surrogates: dict[Pair, SurrogateGrid | None] = {}
    grids_of: dict[Pair, Points | None] = {}
    problems: dict[str, str | None] = {}
    kappa = None
    for pair in pairs:
        if not samples[pair]:
            surrogates[pair], grids_of[pair] = None, None
            problems[pair.value] = "not tuned yet"
            continue
        surrogates[pair], kappa = rebuilt_surrogate(
            job, pair, samples[pair], grid_n=grid_n, named=f" ({pair.value})"
        )
        base = ThresholdSet.from_dict(started[pair.value]) if pair.value in started else None
        grids_of[pair], problems[pair.value] = grid_on_training_trials(
            session, job=job, pair=pair, base=base
        )
    meta |= {"kappa": kappa, "grid_note": problems}
    title = f"BO surrogate and acquisition vs the J grid, per pair ({job_title(job)})"
    return pairs_surrogate_figure(
        surrogates, samples, grids_of, proposed, problems, title=title, meta=meta
    )


def _row_bar(fig: Any, row: int, rows: int, x: float, text: str) -> dict[str, Any]:
    """A colour bar beside one row: as tall as the row, at its height."""
    low, high = fig.layout[f"yaxis{axis_id((row - 1) * 3 + 1)}"].domain
    place = {"y": (low + high) / 2, "len": (high - low) * (1.0 if rows == 1 else 1.05)}
    return colour_bar(x, text, **place)


def pairs_surrogate_figure(
    surrogates: dict[Pair, SurrogateGrid | None],
    samples: dict[Pair, list[Observation]],
    grids: dict[Pair, Points | None],
    proposed: dict[Pair, tuple[float, float] | None],
    problems: dict[str, str | None],
    *,
    title: str,
    meta: dict[str, Any],
) -> Figure:
    """One row per pair: J on the grid, the GP's mean of J and the LCB acquisition.

    Every panel has its colour bar; within a row the grid's and the mean's span one range,
    and every row has its own (J of different pairs are different functions).
    """
    pairs = list(surrogates)
    rows = len(pairs)
    panels = ("J on the grid (GSA)", "surrogate mean of J (GP)", "acquisition (LCB)")
    titles = [f"{p.value}: {panel}" for p in pairs for panel in panels]
    fig = make_subplots(
        rows=rows,
        cols=3,
        subplot_titles=titles,
        horizontal_spacing=0.12,
        vertical_spacing=0.3 / rows,
    )
    layout: dict[str, Any] = {}
    for row, pair in enumerate(pairs, start=1):
        # Each panel its own colour axis (and bar): mean, acquisition, grid.
        j_axis, lcb_axis, grid_axis = (f"coloraxis{3 * row - 2 + k}" for k in range(3))
        j_axis = "coloraxis" if row == 1 else j_axis
        cell = (row - 1) * 3 + 1
        grid, surrogate = grids[pair], surrogates[pair]
        if grid is not None:
            name = f"{pair.value}: J (grid)"
            grid_heatmap(fig, pair, grid, row=row, name=name, coloraxis=grid_axis)
        else:
            why = problems.get(pair.value) or "not known"
            add_note(fig, f"no grid: {why}", f"x{axis_id(cell)} domain", f"y{axis_id(cell)} domain")
        if surrogate is not None:
            for col, name, values, axis_name in (
                (2, "surrogate mean", surrogate.mean, j_axis),
                (3, "acquisition", surrogate.acquisition, lcb_axis),
            ):
                fig.add_heatmap(
                    x=finite_list(surrogate.grid_x),
                    y=finite_list(surrogate.grid_y),
                    z=[finite_list(r) for r in values],
                    name=f"{pair.value}: {name}",
                    coloraxis=axis_name,
                    row=row,
                    col=col,
                )
        else:
            add_note(
                fig,
                f"{pair.value} not tuned yet",
                f"x{axis_id(cell + 1)} domain",
                f"y{axis_id(cell + 1)} domain",
            )
        for col in (1, 2, 3):
            first = row == 1 and col == 1
            point_marks(fig, col, samples[pair], proposed[pair], first=first, row=row)
            pair_axes(fig, pair, col, row)
        j_range = shared_j_range(grid, None if surrogate is None else surrogate.mean)
        ends = [fig.layout[f"xaxis{axis_id(cell + k)}"].domain[1] + 0.005 for k in (0, 1)]
        if surrogate is not None:
            bar = _row_bar(fig, row, rows, ends[1], J_BAR_TITLE)
            layout[j_axis] = {"colorscale": "Viridis", "colorbar": bar} | j_range
            bar = _row_bar(fig, row, rows, 1.0, LCB_BAR_TITLE)
            layout[lcb_axis] = {"colorscale": "Cividis", "colorbar": bar}
        if grid is not None:
            bar = _row_bar(fig, row, rows, ends[0], J_BAR_TITLE)
            layout[grid_axis] = {"colorscale": "Viridis", "colorbar": bar} | j_range
    height = 140 + ROW_HEIGHT_PX * rows
    legend = {"orientation": "h", "y": -0.25 / rows}
    return figure_json(laid_out(fig, title, meta, height=height, legend=legend, **layout))


def pairs_grid_figure(
    grids: Mapping[Pair, Sequence[tuple[float, float, float]]],
    proposed: dict[Pair, tuple[float, float] | None],
    *,
    title: str,
    meta: dict[str, Any],
) -> Figure:
    """One row per pair: the J heatmap of its grid search (cells not evaluated are empty)."""
    pairs = list(grids)
    rows = len(pairs)
    fig = make_subplots(
        rows=rows,
        cols=1,
        subplot_titles=[f"{p.value}: J on the grid" for p in pairs],
        vertical_spacing=0.3 / rows,
    )
    layout: dict[str, Any] = {}
    for row, pair in enumerate(pairs, start=1):
        axis_name = "coloraxis" if row == 1 else f"coloraxis{row}"
        grid_heatmap(
            fig, pair, grids[pair], row=row, name=f"{pair.value}: J (grid)", coloraxis=axis_name
        )
        point_marks(fig, 1, [], proposed[pair], first=row == 1, row=row)
        pair_axes(fig, pair, 1, row)
        low, high = fig.layout[f"yaxis{axis_id(row)}"].domain
        layout[axis_name] = {
            "colorscale": "Viridis",
            "colorbar": {
                "title": {"text": J_BAR_TITLE, "side": "right"},
                "y": (low + high) / 2,
                "len": high - low,
            },
        }
        if not grids[pair]:
            add_note(
                fig,
                f"{pair.value}: no grid points evaluated yet",
                f"x{axis_id(row)} domain",
                f"y{axis_id(row)} domain",
            )
    height = 140 + ROW_HEIGHT_PX * rows
    legend = {"orientation": "h", "y": -0.25 / rows}
    return figure_json(laid_out(fig, title, meta, height=height, legend=legend, **layout))
