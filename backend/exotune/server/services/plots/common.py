"""What every figure shares: the palette, the JSON form, layout helpers, the thresholds drawn."""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import numpy as np
import numpy.typing as npt
import plotly.graph_objects as go
from sqlalchemy.orm import Session

from ....core.types import MODES, TRANSITIONS, Mode, Pair, ThresholdSet, Transition
from ...db.models import SubjectRow, ThresholdSetRow
from ...errors import InvalidInputError
from ...serialization import jsonable
from ..evaluation import thresholds_for
from ..threshold_sets import approved_set

Figure = dict[str, Any]
FloatArray = npt.NDArray[np.float64]

#: Okabe–Ito colours (readable with the common colour-vision deficiencies).
#: The timeline's signal names (the legend's font may drop the dot of θ̇: the words tell them apart).
ANGLE, VELOCITY = "θ angle", "θ̇ velocity"
MODE_COLOURS: dict[Mode, str] = {
    Mode.WALK: "#0072B2",
    Mode.SIT: "#E69F00",
    Mode.STAIR_ASCENT: "#009E73",
    Mode.STAIR_DESCENT: "#CC79A7",
}
MODE_NAMES: dict[Mode, str] = {m: m.value.replace("_", " ") for m in MODES}
#: Markers and lines that are not modes: near-black, vermillion, brown, greys.
INK, ACCENT, FALSE_SWITCH, EVENT, NEUTRAL = "#222222", "#D55E00", "#8C564B", "#555", "#999"


def transition_colour(transition: Transition) -> str:
    """The colour of a transition: that of its non-walk mode."""
    other = transition.target if transition.source is Mode.WALK else transition.source
    return MODE_COLOURS[other]


def unit(transition: Transition) -> str:
    """The unit of a transition's threshold."""
    return "deg/s" if transition.pair is Pair.SIT else "deg"


def counted(n: int, noun: str, plural: str | None = None) -> str:
    """``n`` and the noun in the number it takes: "1 version", "4 versions"."""
    return f"{n} {noun if n == 1 else plural or noun + 's'}"


def padded_range(values: Iterable[float], *, margin: float = 0.08) -> list[float] | None:
    """An axis range holding every finite value with ``margin`` of the span on each side.

    None when no value is finite (the axis keeps its own range). A single value (or
    several equal ones) gets one unit either side: a line there is not on the edge.
    """
    finite = [float(v) for v in values if v is not None and math.isfinite(v)]
    if not finite:
        return None
    low, high = min(finite), max(finite)
    pad = (high - low) * margin if high > low else 1.0
    return [low - pad, high + pad]


def figure_json(fig: go.Figure) -> Figure:
    """The figure as plain JSON values (no template, no nan)."""
    out = jsonable(fig.to_plotly_json())
    out["layout"].pop("template", None)  # "none": plotly.js's own defaults
    return {"data": out["data"], "layout": out["layout"]}


def laid_out(fig: go.Figure, title: str, meta: dict[str, Any], **layout: Any) -> go.Figure:
    """The figure with its title, meta data and layout settings (no template)."""
    fig.update_layout(template="none", title={"text": title, "x": 0.01}, meta=meta, **layout)
    return fig


def axis_id(k: int) -> str:
    """The suffix of subplot ``k``'s axes in plotly's names: x, x2, x3, …"""
    return "" if k == 1 else str(k)


def grid_cell(transition: Transition) -> tuple[int, int, int]:
    """(row, col, subplot number) in the 3 × 2 grid: a row per pair, walk → other on the left."""
    k = TRANSITIONS.index(transition)
    return k // 2 + 1, k % 2 + 1, k + 1


def add_note(fig: go.Figure, text: str, xref: str = "paper", yref: str = "paper") -> None:
    """A grey sentence in the middle of the figure (or of one subplot's domain)."""
    fig.add_annotation(
        text=text, showarrow=False, x=0.5, y=0.5, xref=xref, yref=yref, font={"color": "#666"}
    )


def plot_thresholds(
    session: Session, *, subject: SubjectRow, threshold_set_id: int | None, table_i: bool = False
) -> tuple[ThresholdSet, dict[str, Any]]:
    """The set to plot with (the given one, else the approved one, else Table I) and a caption.

    ``table_i`` asks for the Table I defaults even when the subject has an approved set.
    """
    if table_i and threshold_set_id is not None:
        raise InvalidInputError("Ask for a threshold set or for the Table I defaults, not both.")
    if threshold_set_id is None and not table_i:
        row = approved_set(session, subject_id=subject.id)
        threshold_set_id = None if row is None else row.id
    thresholds, used = thresholds_for(session, subject=subject, threshold_set_id=threshold_set_id)
    if used["id"] is None:
        caption = "Table I defaults"
    else:
        status = session.get_one(ThresholdSetRow, used["id"]).status
        caption = f"threshold set v{used['version']} ({status})"
    return thresholds, used | {"caption": caption}
