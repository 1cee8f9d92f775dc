"""The report's figures as inline SVG, drawn with matplotlib (Agg, no display, no pyplot).

Text stays text in the SVG (``svg.fonttype: none``) so it is searchable in the HTML and
in the PDF; each figure gets its own hash salt, so the ids of several inline SVGs in one
document do not collide.
"""

from __future__ import annotations

import functools
import io
import re
import threading
from collections.abc import Callable, Sequence
from typing import Any, ParamSpec, TypeVar

import matplotlib
import numpy as np
from markupsafe import Markup
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ...core.types import TRANSITIONS, Mode
from ..services.plots.common import (
    ACCENT,
    INK,
    MODE_COLOURS,
    NEUTRAL,
    transition_colour,
    unit,
)
from .evidence import PairEvidence
from .trajectories import ModeTrajectory

# No display: should anything import pyplot later, it gets Agg (the report itself draws on
# Figure objects and writes SVG with the SVG canvas, never through pyplot).
matplotlib.use("Agg")

_RC: dict[Any, Any] = {  # (matplotlib types the keys as one long Literal)
    "svg.fonttype": "none",
    "font.family": "DejaVu Sans",
    "font.size": 8,
    "axes.titlesize": 9,
    "axes.spines.top": False,
    "axes.spines.right": False,
}
# rcParams are global and matplotlib reads them while a figure is built and written: one
# figure at a time, built and written inside the report's settings (see ``drawn``).
_lock = threading.RLock()
P = ParamSpec("P")
R = TypeVar("R")
_PROLOGUE = re.compile(r"^.*?(?=<svg)", re.DOTALL)
_METADATA = re.compile(r"<metadata>.*?</metadata>\s*", re.DOTALL)
STATUS_MARKERS = {"proposed": "o", "approved": "o", "superseded": "s", "rejected": "x"}


def svg(fig: Figure, title: str, *, key: str) -> Markup:
    """The figure as an ``<svg>`` element to inline (no XML prologue), titled for readers.

    ``key`` names the figure within the document: its ids are salted with it, and the
    output has no date, so the same data give the same SVG.
    """
    buffer = io.StringIO()
    with _lock, matplotlib.rc_context({"svg.hashsalt": f"exotune-{key}"}):
        fig.savefig(buffer, format="svg", metadata={"Date": None})
    text = _PROLOGUE.sub("", buffer.getvalue(), count=1)
    text = _METADATA.sub("", text, count=1)  # RDF naming outside vocabularies: not needed
    text = text.replace("<svg ", f'<svg role="img" aria-label="{_attr(title)}" ', 1)
    return Markup(text)  # noqa: S704 - matplotlib's own output, the label is escaped


def _attr(text: str) -> str:
    return text.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;")


def drawn(draw: Callable[P, R]) -> Callable[P, R]:
    """Run a figure function under the lock, with the report's rcParams."""

    @functools.wraps(draw)
    def locked(*args: P.args, **kwargs: P.kwargs) -> R:
        with _lock, matplotlib.rc_context(_RC):
            return draw(*args, **kwargs)

    return locked


def _figure(width_in: float, height_in: float) -> Figure:
    return Figure(figsize=(width_in, height_in), layout="constrained")


@drawn
def history_figure(history: dict[str, Any]) -> Markup | None:
    """Each threshold over the versions (marker by status), the Table I default dashed."""
    versions = history["versions"]
    if not versions:
        return None
    fig = _figure(7.0, 5.2)
    axes = fig.subplots(3, 2, sharex=True)
    x = [v["version"] for v in versions]
    for k, t in enumerate(TRANSITIONS):
        ax: Axes = axes[k // 2][k % 2]
        colour = transition_colour(t)
        y = [v["values"].get(t.value, np.nan) for v in versions]
        ax.plot(x, y, color=colour, linewidth=1)
        for status, marker in STATUS_MARKERS.items():
            pick = [i for i, v in enumerate(versions) if v["status"] == status]
            if pick:
                ax.plot(
                    [x[i] for i in pick],
                    [y[i] for i in pick],
                    marker,
                    color=colour,
                    markerfacecolor="none" if status == "proposed" else colour,
                    label=status,
                )
        if history["defaults"] is not None:
            ax.axhline(history["defaults"][t.value], color=NEUTRAL, linestyle="--", linewidth=1)
        ax.set_title(f"{t.value} ({history['units'][t.value]})")
        ax.set_xticks(x)
        if k >= 4:
            ax.set_xlabel("version")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncols=4, frameon=False)
    return svg(fig, "Threshold values per version", key="history")


@drawn
def trajectories_figure(modes: Sequence[ModeTrajectory]) -> Markup:
    """2 × 2 panels: the subject's mean ± SD per mode against the reference mean ± SD."""
    fig = _figure(7.0, 5.6)
    axes = fig.subplots(2, 2)
    for k, item in enumerate(modes):
        ax: Axes = axes[k // 2][k % 2]
        pct = np.linspace(0.0, 100.0, len(item.reference_mean_deg))
        ax.plot(pct, item.reference_mean_deg, color=INK, linewidth=1.2, label="reference mean")
        if item.reference_sd_deg is not None:
            ax.fill_between(
                pct,
                item.reference_mean_deg - item.reference_sd_deg,
                item.reference_mean_deg + item.reference_sd_deg,
                color=NEUTRAL,
                alpha=0.25,
                linewidth=0,
                label="reference ± SD",
            )
        if item.reference_extra_deg is not None:
            ax.plot(pct, item.reference_extra_deg, color=INK, linestyle="--", linewidth=1)
        colour = MODE_COLOURS[item.mode]
        if item.n_cycles:
            own = np.linspace(0.0, 100.0, item.cycles_deg.shape[1])
            mean = item.cycles_deg.mean(axis=0)
            sd = item.cycles_deg.std(axis=0, ddof=1) if item.n_cycles > 1 else np.zeros_like(mean)
            ax.fill_between(own, mean - sd, mean + sd, color=colour, alpha=0.3, linewidth=0)
            ax.plot(own, mean, color=colour, linewidth=1.8, label="subject mean ± SD")
        else:
            ax.text(0.5, 0.5, "no cycles", transform=ax.transAxes, ha="center", color="#666")
        name = item.mode.value.replace("_", " ")
        ax.set_title(f"{name} (n = {item.n_cycles})")
        ax.set_xlabel(item.x_label, fontsize=7.5)
        ax.set_ylabel("thigh angle (deg)")
    handles: list[Any] = []
    labels: list[str] = []
    for ax in fig.axes:
        for handle, label in zip(*ax.get_legend_handles_labels(), strict=True):
            if label not in labels:
                handles.append(handle)
                labels.append(label)
    fig.legend(handles, labels, loc="outside lower center", ncols=3, frameon=False)
    return svg(fig, "Thigh-angle trajectories per mode against the reference", key="modes")


@drawn
def evidence_figure(item: PairEvidence) -> Markup:
    """Best J so far per evaluation (BO and grid runs); the grid of J with BO's samples."""
    with_grid = (
        item.grid_j is not None
        and item.grid_axis is not None
        and bool(np.isfinite(item.grid_j).any())
    )
    fig = _figure(7.0, 3.0)
    axes = fig.subplots(1, 2 if with_grid else 1, squeeze=False)[0]
    ax: Axes = axes[0]
    for run, colour in [(r, MODE_COLOURS[Mode.WALK]) for r in item.bo] + [
        (r, NEUTRAL) for r in item.grid
    ]:
        x = np.arange(1, len(run.evaluations) + 1)
        label = f"job {run.job_id} ({run.method.upper()})"
        ax.step(x, run.best_so_far, where="post", color=colour, label=label)
        if run.method == "bo":
            ax.plot(x, [o.y for o in run.evaluations], ".", color=colour, alpha=0.5)
    ax.set_xscale("log" if any(len(r.evaluations) > 60 for r in item.grid) else "linear")
    ax.set_xlabel("evaluations")
    ax.set_ylabel("best J so far (training trials)")
    ax.set_title(f"{item.pair.value}: convergence")
    ax.legend(frameon=False, loc="upper right")
    if with_grid:
        assert item.grid_axis is not None
        assert item.grid_j is not None
        go_t, back = item.pair.transitions
        grid_ax: Axes = axes[1]
        mesh = grid_ax.pcolormesh(
            item.grid_axis, item.grid_axis, item.grid_j, cmap="viridis", shading="nearest"
        )
        fig.colorbar(mesh, ax=grid_ax, label="J (grid)")
        for run in item.bo:
            grid_ax.plot(
                [o.x[0] for o in run.evaluations],
                [o.x[1] for o in run.evaluations],
                "o-",
                color="white",
                markeredgecolor="black",
                markersize=3,
                linewidth=0.6,
            )
        for run in item.bo + item.grid:
            if run.proposed is not None:
                grid_ax.plot(
                    *run.proposed,
                    "D" if run.method == "bo" else "X",
                    color=ACCENT if run.method == "bo" else "white",
                    markeredgecolor="black",
                    markersize=7,
                    label=f"proposal of job {run.job_id}",
                )
        grid_ax.set_xlabel(f"{go_t.value} threshold ({unit(go_t)})")
        grid_ax.set_ylabel(f"{back.value} threshold ({unit(back)})")
        grid_ax.set_title("J on the grid, BO samples (white)")
        grid_ax.legend(frameon=False, fontsize=7)
    return svg(fig, f"Tuning evidence for the pair {item.pair.value}", key=item.pair.value)
