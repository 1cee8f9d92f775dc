"""A tuning job's accuracy before and after, and its convergence; what the job figures share."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import plotly.graph_objects as go
from sqlalchemy.orm import Session

from ....core.tuning import Observation
from ....core.types import TRANSITIONS, Mode, Pair
from ...db.models import BoObservationRow, TuningJobRow
from ...errors import ConflictError
from ..jobs import ALL_PAIRS, get_job, job_pairs, observations
from .common import (
    ACCENT,
    INK,
    MODE_COLOURS,
    NEUTRAL,
    Figure,
    add_note,
    counted,
    figure_json,
    laid_out,
)

#: How the figures name and mark an evaluation by where its point came from.
SOURCE_NAMES = {
    "current": "current thresholds",
    "sba": "SBA estimate",
    "initial": "initial (Halton)",
    "model": "GP-guided",
    "manual": "manual",
    "grid": "grid point",
    "earlier": "earlier step's point",
}
SOURCE_SYMBOLS = {
    "current": "square",
    "sba": "diamond",
    "initial": "circle-open",
    "model": "circle",
    "manual": "star",
    "grid": "circle",
    "earlier": "triangle-down-open",
}


def refuse_sba(job: TuningJobRow, what: str) -> None:
    """Refuse (409) to plot ``what`` of an SBA job, which evaluates no objective."""
    if job.method == "sba":
        raise ConflictError(
            f"Tuning job {job.id} is an SBA job. SBA evaluates no objective; "
            f"there is no {what} to plot."
        )


def job_title(job: TuningJobRow) -> str:
    """How a figure's title names the job."""
    pair = "all pairs" if job.pair == ALL_PAIRS else job.pair
    return f"job {job.id}, {job.method.upper()} {pair}"


def pair_colour(pair: Pair) -> str:
    """The colour of a pair: that of its non-walk mode."""
    return MODE_COLOURS[pair.transitions[0].target]


def observations_by_pair(
    job: TuningJobRow, rows: Sequence[BoObservationRow]
) -> dict[Pair, list[tuple[int, Observation]]]:
    """A multi-pair job's stored evaluations per pair (in the job's pair order), numbered."""
    out: dict[Pair, list[tuple[int, Observation]]] = {p: [] for p in job_pairs(job)}
    first = next(iter(out))
    for row, obs in zip(rows, stored_observations(rows), strict=True):
        out[Pair.parse(row.pair) if row.pair else first].append((row.iteration, obs))
    return out


def stored_observations(rows: Sequence[BoObservationRow]) -> list[Observation]:
    """The job's stored evaluations as core Observations."""
    return [Observation((float(o.x[0]), float(o.x[1])), float(o.y), o.source) for o in rows]


def _finished_result(job: TuningJobRow, what: str) -> dict[str, Any]:
    if job.result is not None:
        return job.result
    if job.status in ("queued", "running"):
        raise ConflictError(
            f"Tuning job {job.id} is {job.status}: its {what} is known when it has finished."
        )
    reason = f" ({job.error})" if job.error else ""
    raise ConflictError(f"Tuning job {job.id} {job.status} without a result{reason}.")


def job_accuracy(session: Session, *, job_id: int) -> Figure:
    """Accuracy per transition before and after a finished job, on its evaluation trials.

    A job of pair ``"all"`` shows the whole run: the base set against the final one, on
    the trials that no pair trained on.
    """
    job = get_job(session, job_id=job_id)
    result = _finished_result(job, "accuracy")
    trials = counted(len(result["before"].get("trials", [])), "evaluation trial")
    meta = {"job_id": job.id, "method": job.method, "pair": job.pair, "status": job.status}
    return accuracy_figure(
        result["before"],
        result["after"],
        title="Accuracy before and after tuning",
        subtitle=f"{job_title(job)}, on {trials}",
        meta=meta,
    )


#: The two bar series: name, colour (one per series, so the legend shows what is drawn).
ACCURACY_SERIES = (
    ("before (current thresholds)", NEUTRAL),
    ("after (tuned thresholds)", ACCENT),
)
#: The accuracy axis ends past 100 % so that the count beside a full bar fits.
ACCURACY_AXIS_END = 128


def accuracy_figure(
    before: dict[str, Any],
    after: dict[str, Any],
    *,
    title: str,
    subtitle: str,
    meta: dict[str, Any],
) -> Figure:
    """Horizontal grouped bars per transition (and overall): before grey, after in the accent.

    Bars lie down so that each one's count ("3 of 4") has room at its end, however narrow
    the figure; a transition with no labelled instance says so in its row.
    """
    names = [t.value for t in TRANSITIONS] + ["overall"]
    fig = go.Figure()
    for (label, colour), report in zip(ACCURACY_SERIES, (before, after), strict=True):
        counts = [report["transitions"].get(n, {}) for n in names[:-1]] + [report["overall"]]
        x = [c.get("accuracy") if c.get("total") else None for c in counts]
        text = [f"{c['correct']} of {c['total']}" if c.get("total") else "" for c in counts]
        hover = [
            f"{n} {label.split(' ')[0]}: {c.get('correct', 0)} of {c.get('total', 0)} correct"
            + ("" if a is None else f" ({a:.1f} %)")
            for n, c, a in zip(names, counts, x, strict=True)
        ]
        fig.add_bar(
            x=x,
            y=names,
            orientation="h",
            name=label,
            text=text,
            textposition="outside",
            textfont={"size": 12},
            cliponaxis=False,
            marker_color=colour,
            hovertext=hover,
            hoverinfo="text",
        )
    missing = [n for n in names[:-1] if not before["transitions"].get(n, {}).get("total")]
    for n in missing if len(missing) < len(names) - 1 else []:  # else one note says it all
        fig.add_annotation(
            x=0,
            y=n,
            text="no labelled transitions",
            showarrow=False,
            xanchor="left",
            font={"color": "#666", "size": 12},
        )
    fig.update_xaxes(
        title_text="correctly detected transitions (%)",
        range=[0, ACCURACY_AXIS_END],
        tickvals=list(range(0, 101, 20)),
    )
    fig.update_yaxes(
        title_text="transition", type="category", categoryarray=names, autorange="reversed"
    )
    if len(missing) == len(names) - 1:
        add_note(fig, "no labelled transitions in the evaluation trials")
    fig = laid_out(
        fig,
        title,
        meta,
        barmode="group",
        bargap=0.25,
        height=480,
        legend={"orientation": "h", "x": 0, "y": 1.0, "yanchor": "bottom", "traceorder": "normal"},
    )
    # A short title and the job in a subtitle: one long line was cut in the half-width panel;
    # the legend sits between them and the bars.
    return _subtitled(fig, subtitle, top_px=108)


def job_convergence(session: Session, *, job_id: int) -> Figure:
    """J per evaluation and the best so far, from the stored observations (also while running)."""
    job = get_job(session, job_id=job_id)
    refuse_sba(job, "convergence")
    rows = observations(session, job_id=job.id)
    stored = stored_observations(rows)
    chosen = None if not job.result else job.result.get("best_j")
    total = job.progress.get("total") if job.progress else None
    meta = {"job_id": job.id, "method": job.method, "status": job.status, "total": total}
    done = f"{len(stored)} of {total}" if total else str(len(stored))
    title = "Convergence of J"  # short, the job in the subtitle: the panel is half the page
    subtitle = f"{job_title(job)}: {done} evaluations ({job.status})"
    if job.pair == ALL_PAIRS:
        by_pair = observations_by_pair(job, rows)
        chosen_by_pair = (job.result or {}).get("best_j_by_pair") or {}
        meta["pairs"] = [p.value for p in by_pair]
        return pairs_convergence_figure(
            by_pair, chosen_by_pair, title=title, subtitle=subtitle, meta=meta
        )
    return convergence_figure(stored, chosen, title=title, subtitle=subtitle, meta=meta)


def pairs_convergence_figure(
    samples: dict[Pair, list[tuple[int, Observation]]],
    chosen_j: dict[str, float | None],
    *,
    title: str,
    subtitle: str,
    meta: dict[str, Any],
) -> Figure:
    """A multi-pair job: per pair, J of its evaluations and its best so far, in run order.

    The x axis counts evaluations across the pairs; each pair has its own colour and
    legend group, titled with the pair (J of different pairs are different functions,
    so each pair's best so far starts afresh). A pair's evaluations are circles of its
    colour: shaped by source, its legend entry showed only the first one's shape.
    """
    fig = go.Figure()
    for pair, numbered in samples.items():
        colour, name = pair_colour(pair), pair.value
        x = [k for k, _ in numbered]
        y = [o.y for _, o in numbered]
        fig.add_scatter(
            x=x,
            y=y,
            name="J of the evaluation",
            legendgroup=name,
            legendgrouptitle={"text": name},
            mode="markers",
            # One shape for all: a legend entry shows one marker (the source is in the hover).
            marker={"color": colour, "size": 8, "symbol": "circle"},
            hovertext=[
                f"{name} #{k} ({SOURCE_NAMES.get(o.source, o.source)}): "
                f"{o.x[0]:.3g}, {o.x[1]:.3g} → J {o.y:.4g}"
                for k, o in numbered
            ],
            hoverinfo="text",
        )
        fig.add_scatter(
            x=x,
            y=np.minimum.accumulate(y).tolist() if y else [],
            name="best so far",
            legendgroup=name,
            mode="lines",
            line={"shape": "hv", "color": colour},
        )
        chosen = chosen_j.get(name)
        if chosen is not None and math.isfinite(chosen) and x:
            fig.add_scatter(
                x=[x[0], x[-1]],
                y=[chosen, chosen],
                name="J of the proposed thresholds",
                legendgroup=name,
                mode="lines",
                line={"dash": "dash", "color": INK, "width": 1},
            )
    fig.update_xaxes(title_text="evaluation (iteration, across the pairs)", rangemode="tozero")
    fig.update_yaxes(title_text="J on the training trials")
    if not any(samples.values()):
        add_note(fig, "no evaluations yet")
    legend = {"orientation": "h", "y": -0.2, "yanchor": "top", "groupclick": "togglegroup"}
    # Under the plot, the three pairs' legend groups stack in a half-page panel: room for them.
    return _subtitled(laid_out(fig, title, meta, height=700, legend=legend), subtitle)


def convergence_figure(
    samples: Sequence[Observation],
    chosen_j: float | None,
    *,
    title: str,
    subtitle: str,
    meta: dict[str, Any],
) -> Figure:
    """J of every evaluation (one trace, and shape, per source) and the best so far as a step.

    One trace per source so that each legend entry shows the shape its points have.
    """
    fig = go.Figure()
    x = list(range(1, len(samples) + 1))
    y = [o.y for o in samples]
    best = np.minimum.accumulate(y).tolist() if y else []
    for source in dict.fromkeys(o.source for o in samples):
        mine = [(k, o) for k, o in zip(x, samples, strict=True) if o.source == source]
        fig.add_scatter(
            x=[k for k, _ in mine],
            y=[o.y for _, o in mine],
            name=f"J of the evaluation: {SOURCE_NAMES.get(source, source)}",
            mode="markers",
            marker={
                "color": MODE_COLOURS[Mode.WALK],
                "size": 8,
                "symbol": SOURCE_SYMBOLS.get(source, "circle"),
            },
            hovertext=[
                f"#{k} ({SOURCE_NAMES.get(o.source, o.source)}): {o.x[0]:.3g}, {o.x[1]:.3g}"
                f" → J {o.y:.4g}"
                for k, o in mine
            ],
            hoverinfo="text",
        )
    fig.add_scatter(
        x=x, y=best, name="best so far", mode="lines", line={"shape": "hv", "color": ACCENT}
    )
    if chosen_j is not None and math.isfinite(chosen_j):
        fig.add_hline(
            y=chosen_j,
            line={"dash": "dash", "color": INK, "width": 1},
            name="J of the proposed thresholds",
            showlegend=True,
        )
    fig.update_xaxes(title_text="evaluation (iteration)", rangemode="tozero")
    fig.update_yaxes(title_text="J on the training trials")
    if not samples:
        add_note(fig, "no evaluations yet")
    legend = {"orientation": "h", "x": 0, "y": -0.2, "yanchor": "top"}  # beside: it ate the plot
    return _subtitled(laid_out(fig, title, meta, height=480, legend=legend), subtitle)


def _subtitled(fig: go.Figure, subtitle: str, *, top_px: int = 72) -> Figure:
    """The figure as JSON with ``subtitle`` under its title, both in a top margin of ``top_px``.

    The title hangs from the top with padding; the margin is set (with the page's other
    three), as the title's automargin left the subtitle on the plot or on a legend.
    """
    fig.update_layout(
        title={
            "subtitle": {"text": subtitle},
            "yref": "container",
            "y": 1,
            "yanchor": "top",
            "pad": {"t": 12},
        },
        margin={"t": top_px, "r": 20, "b": 45, "l": 60},
    )
    return figure_json(fig)
