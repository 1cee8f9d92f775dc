"""The timeline of one trial: signals, gait events, GT vs FSM mode bands, transitions."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt
import plotly.graph_objects as go
from plotly.subplots import make_subplots
from sqlalchemy.orm import Session

from ....core.accuracy import TrialAccuracy
from ....core.events import EventKind, EventStream
from ....core.explain import Decision, Explanation
from ....core.types import MODES
from ...db.models import SubjectRow, VisitSessionRow
from ...errors import InvalidInputError
from ...serialization import finite_list
from ..samples import decimation_step
from ..trial_rows import get_trial
from .common import (
    ACCENT,
    ANGLE,
    EVENT,
    FALSE_SWITCH,
    INK,
    MODE_COLOURS,
    MODE_NAMES,
    NEUTRAL,
    VELOCITY,
    Figure,
    FloatArray,
    figure_json,
    laid_out,
    plot_thresholds,
)
from .timeline_data import timeline_data
from .timeline_explain import (
    COMPARE_COLOUR,
    SHOWN_COLOUR,
    add_threshold_ticks,
    explanation_json,
    in_window,
)

DEFAULT_MAX_POINTS = 4000


def trial_timeline(
    session: Session,
    *,
    trial_id: int,
    threshold_set_id: int | None = None,
    t0_s: float | None = None,
    t1_s: float | None = None,
    max_points: int = DEFAULT_MAX_POINTS,
    table_i: bool = False,
    compare_threshold_set_id: int | None = None,
    compare_table_i: bool = False,
) -> Figure:
    """θ, θ̇, GRF, events, GT vs FSM bands, detected/missed transitions and the FSM's decisions.

    With ``compare_threshold_set_id`` (or ``compare_table_i``) the decisions and explanations
    of a second set come too (``meta.compare``), and its thresholds are drawn beside.
    """
    trial = get_trial(session, trial_id=trial_id)
    subject = session.get_one(
        SubjectRow, session.get_one(VisitSessionRow, trial.session_id).subject_id
    )
    thresholds, used = plot_thresholds(
        session, subject=subject, threshold_set_id=threshold_set_id, table_i=table_i
    )
    data = timeline_data(session, trial=trial, subject=subject, thresholds=thresholds)
    drawn = [(data, used, SHOWN_COLOUR)]
    if compare_threshold_set_id is not None or compare_table_i:
        other, other_used = plot_thresholds(
            session,
            subject=subject,
            threshold_set_id=compare_threshold_set_id,
            table_i=compare_table_i,
        )
        other_data = timeline_data(session, trial=trial, subject=subject, thresholds=other)
        drawn.append((other_data, other_used, COMPARE_COLOUR))
    core = data.core
    origin = data.origin_s
    relative = core.time_s - origin
    start = 0.0 if t0_s is None else t0_s
    stop = float(relative[-1]) if t1_s is None else t1_s
    if not start <= stop:
        raise InvalidInputError(f"The window needs t0 ≤ t1, got t0 = {start:g} > t1 = {stop:g}.")
    window = np.flatnonzero((relative >= start) & (relative <= stop))
    if not len(window):
        raise InvalidInputError(
            f"The window [{start:g}, {stop:g}] s holds no samples of trial {trial.id}, "
            f"which lasts {relative[-1]:.2f} s (times count from its start)."
        )
    step = decimation_step(len(window), max_points)  # as the samples endpoint strides
    lo, hi = float(relative[window[0]]), float(relative[window[-1]])
    until = hi + float(np.median(np.diff(relative)))  # events of the last sample's period
    explained, ticks = [], []
    for d, u, colour in drawn:
        explained.append(_set_json(d.explanation, u, origin, lo, until))
        ticks.append((in_window(d.explanation, origin, lo, until), u["caption"], colour))
    meta = {
        "trial_id": trial.id,
        "subject": subject.code,
        "threshold_set": {k: used[k] for k in ("id", "source", "caption")},
        "time_origin_s": origin,
        "window_s": [float(relative[window[0]]), float(relative[window[-1]])],
        "n_samples": len(core),
        "step": step,
        "disagreements": data.disagreements,
        "decisions": explained[0]["decisions"],
        "explanations": explained[0]["explanations"],
        "compare": explained[1] if len(explained) > 1 else None,
    }
    title = f"Trial {trial.id} of {subject.code}: GT vs FSM with {used['caption']}"
    return timeline_figure(
        relative,
        core.thigh_angle_deg,
        data.velocity_deg_s,
        core.grf,
        data.events,
        data.rows,
        data.accuracy,
        origin=origin,
        thr_band_deg=thresholds.thr_band_deg,
        window=window,
        step=step,
        title=title,
        meta=meta,
        ticks=ticks,
    )


def _set_json(
    explanation: Explanation, used: dict[str, Any], origin: float, lo: float, hi: float
) -> dict[str, Any]:
    """A set's caption, its decisions in the window and its explanations, as JSON."""
    return {
        "threshold_set": {k: used[k] for k in ("id", "source", "caption")},
        **explanation_json(explanation, origin, lo, hi),
    }


def _runs(
    time_s: FloatArray, codes: npt.NDArray[Any], end_s: float
) -> list[tuple[float, float, int]]:
    """(start, end, code) of each run of equal codes; runs of -1 (no mode) are left out."""
    change = np.flatnonzero(codes[1:] != codes[:-1]) + 1
    starts = np.concatenate(([0], change)).astype(int)
    ends = np.concatenate((time_s[change], [end_s]))
    return [
        (float(time_s[s]), float(e), int(codes[s]))
        for s, e in zip(starts.tolist(), ends.tolist(), strict=True)
        if codes[s] >= 0
    ]


def timeline_figure(
    time_s: FloatArray,
    angle_deg: FloatArray,
    velocity_deg_s: FloatArray,
    grf: FloatArray,
    events: EventStream,
    mode_rows: dict[str, npt.NDArray[Any] | None],
    accuracy: TrialAccuracy | None,
    *,
    origin: float,
    thr_band_deg: tuple[float, float],
    window: npt.NDArray[np.int64],
    step: int,
    title: str,
    meta: dict[str, Any],
    ticks: Sequence[tuple[list[Decision], str, str]] = (),
) -> Figure:
    """Four stacked rows over time: θ, θ̇, GRF and the mode bands with the transitions.

    ``ticks`` are ``(decisions, caption, colour)`` of each threshold set drawn: its
    thresholds on their feature at each judged event (``timeline_explain``).

    ``time_s`` counts from the trial's start (``origin``, in the samples' time base); ``window``
    holds the indices of the samples in the window, of which every ``step``-th is drawn;
    bands and events are clipped to the window but never decimated.
    """
    fig = make_subplots(
        rows=4, cols=1, shared_xaxes=True, vertical_spacing=0.03, row_heights=[0.3, 0.25, 0.25, 0.2]
    )
    shown = window[::step]
    t = time_s[shown]
    lo, hi = float(time_s[window[0]]), float(time_s[window[-1]])
    dt = float(np.median(np.diff(time_s))) if len(time_s) > 1 else 0.0
    for row, name, values in (
        (1, ANGLE, angle_deg),
        (2, VELOCITY, velocity_deg_s),
        (3, "GRF", grf),
    ):
        fig.add_scatter(
            x=finite_list(t),
            y=finite_list(values[shown]),
            name=name,
            mode="lines",
            line={"color": "#333333", "width": 1.2},
            legendgroup="signals",
            legendgrouptitle_text="signals",
            row=row,
            col=1,
        )
    fig.add_hrect(
        y0=thr_band_deg[0],
        y1=thr_band_deg[1],
        row=1,
        col=1,
        fillcolor=NEUTRAL,
        opacity=0.2,
        line_width=0,
        layer="below",
        name="THR band",
        showlegend=True,
        legendgroup="signals",
    )
    rel_ev = events.time_s - origin
    in_window = (rel_ev >= lo) & (rel_ev <= hi + dt)
    for kind, name, row, symbol in (
        (EventKind.MHF, "MHF", 1, "triangle-up"),
        (EventKind.HS, "HS", 3, "triangle-down"),
        (EventKind.THR_UP, "THR up", 2, "triangle-right"),
        (EventKind.THR_DOWN, "THR down", 2, "triangle-left"),
    ):
        pick = np.flatnonzero(events.of_kind(kind) & in_window)
        value = events.value[pick]
        y = {1: events.angle_deg[pick], 2: value, 3: grf[events.index[pick]]}[row]
        hover = [
            f"{name} at {x:.2f} s<br>{_icf_text(kind, v)}"
            for x, v in zip(rel_ev[pick].tolist(), value.tolist(), strict=True)
        ]
        fig.add_scatter(
            x=finite_list(rel_ev[pick]),
            y=finite_list(y),
            name=name,
            mode="markers",
            marker={"symbol": symbol, "size": 8, "color": EVENT},
            hovertext=hover,
            hoverinfo="text",
            legendgroup="events",
            legendgrouptitle_text="events",
            row=row,
            col=1,
        )
    for k, (decisions, caption, colour) in enumerate(ticks):
        add_threshold_ticks(
            fig, decisions, origin, caption=caption, colour=colour, group=f"thresholds-{k}"
        )
    _mode_bands(fig, time_s, mode_rows, lo, hi + dt, row=4)
    if accuracy is not None:
        _transition_marks(fig, accuracy, origin, lo, hi + dt, row=4)
    categories = [name for name in mode_rows if mode_rows[name] is not None]
    fig.update_yaxes(title_text="θ (deg)", row=1, col=1)
    fig.update_yaxes(title_text="θ̇ (deg/s)", row=2, col=1)
    fig.update_yaxes(title_text="GRF (device units)", row=3, col=1)
    fig.update_yaxes(
        type="category", categoryorder="array", categoryarray=categories[::-1], row=4, col=1
    )
    fig.update_xaxes(title_text="time since the trial started (s)", row=4, col=1)
    fig.update_xaxes(range=[lo, hi + dt])
    return figure_json(
        laid_out(
            fig,
            title,
            meta,
            barmode="overlay",
            height=820,
            hovermode="closest",
            uniformtext={"minsize": 9, "mode": "hide"},
        )
    )


def _icf_text(kind: EventKind, value: float) -> str:
    if kind is EventKind.MHF:
        return f"ICF-1 = θ = {value:.1f} deg"
    if kind is EventKind.HS:
        if math.isnan(value):
            return "ICF-2: no MHF of this swing (none since the previous HS, or too old)"
        return f"ICF-2 = θ(MHF) − θ(HS) = {value:.1f} deg"
    return f"ICF-3 = θ̇ = {value:.1f} deg/s"


def _mode_bands(
    fig: go.Figure,
    time_s: FloatArray,
    rows: dict[str, npt.NDArray[Any] | None],
    lo: float,
    hi: float,
    *,
    row: int,
) -> None:
    """One horizontal bar trace per mode: its intervals in each band row (GT, FSM, device)."""
    end = float(time_s[-1]) + (float(time_s[-1] - time_s[-2]) if len(time_s) > 1 else 0.0)
    spans: dict[int, list[tuple[str, float, float]]] = {m.code: [] for m in MODES}
    for band, codes in rows.items():
        if codes is None:
            continue
        for a, b, code in _runs(time_s, np.asarray(codes, dtype=np.int64), end):
            a, b = max(a, lo), min(b, hi)
            if b > a:
                spans[code].append((band, a, b))
    for mode in MODES:
        items = spans[mode.code]
        fig.add_bar(
            y=[band for band, _, _ in items],
            x=[b - a for _, a, b in items],
            base=[a for _, a, _ in items],
            orientation="h",
            name=MODE_NAMES[mode],
            marker={"color": MODE_COLOURS[mode]},
            # the mode's name inside each interval wide enough for it: never colour alone
            text=[MODE_NAMES[mode]] * len(items),
            textposition="inside",
            insidetextanchor="middle",
            constraintext="inside",
            legendgroup="modes",
            legendgrouptitle_text="modes",
            hoverinfo="text",
            hovertext=[f"{band}: {MODE_NAMES[mode]}, {a:.2f}–{b:.2f} s" for band, a, b in items],
            row=row,
            col=1,
        )


def _transition_marks(
    fig: go.Figure, accuracy: TrialAccuracy, origin: float, lo: float, hi: float, *, row: int
) -> None:
    """Detected and missed transitions and false switches, all on the FSM row.

    A missed transition's ✖ stands on the FSM row at the label's time, where its detection is
    missing (on the labels row it hid under the label's own marker).
    """
    detected, missed, false = [], [], []
    for d in accuracy.detections:
        gt = d.gt_time_s - origin
        if d.detected and d.detected_time_s is not None and d.delay_s is not None:
            text = f"{d.transition.value} labelled at {gt:.2f} s<br>"
            text += f"detected at {d.detected_time_s - origin:.2f} s (delay {d.delay_s:+.2f} s)"
            detected.append((d.detected_time_s - origin, text))
        else:
            missed.append((gt, f"{d.transition.value} labelled at {gt:.2f} s<br>missed"))
    for f in accuracy.false_switches:
        t = f.time_s - origin
        text = f"false switch {MODE_NAMES[f.source]} → {MODE_NAMES[f.target]} at {t:.2f} s"
        false.append((t, text))
    for name, items, band, symbol, colour in (
        ("detected", detected, "FSM replay", "circle", INK),
        ("missed", missed, "FSM replay", "x", ACCENT),
        ("false switch", false, "FSM replay", "diamond-open", FALSE_SWITCH),
    ):
        shown = [(x, text) for x, text in items if lo <= x <= hi]
        fig.add_scatter(
            x=[x for x, _ in shown],
            y=[band] * len(shown),
            name=name,
            mode="markers",
            marker={
                "symbol": symbol,
                "size": 13 if symbol == "x" else 10,
                "color": colour,
                "line": {"width": 1.5, "color": "white" if symbol == "circle" else colour},
            },
            hovertext=[text for _, text in shown],
            hoverinfo="text",
            legendgroup="transitions",
            legendgrouptitle_text="transitions",
            row=row,
            col=1,
        )
    lines = [  # a dotted line through every row at each labelled transition
        {
            "type": "line",
            "name": f"{d.transition.value} labelled",
            "xref": "x",
            "yref": "paper",
            "x0": gt,
            "x1": gt,
            "y0": 0,
            "y1": 1,
            "line": {"color": NEUTRAL, "width": 1, "dash": "dot"},
            "layer": "below",
        }
        for d in accuracy.detections
        if lo <= (gt := d.gt_time_s - origin) <= hi
    ]
    # one update: add_vline per line re-validates every shape so far (quadratic time)
    fig.update_layout(shapes=[*fig.layout.shapes, *lines])
