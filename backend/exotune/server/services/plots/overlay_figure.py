"""The layout of the overlay figure: curves per instance, markers, threshold lines.

Rows by the transition's pair: W-SA/SA-W one row, θ, whose MHF points are ICF-1; W-SD/SD-W
θ with its heel strikes, then ICF-2 at each heel strike; W-S/S-W θ with the THR band, then
θ̇, whose value at the band entry is ICF-3. The thresholds lie on the feature's row.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import plotly.graph_objects as go
from plotly.subplots import make_subplots

from ....core.types import ICF_OF, Pair, Transition
from ...serialization import finite_list
from .common import NEUTRAL, Figure, FloatArray, axis_id, figure_json, laid_out, padded_range, unit

#: One colour per trial (Paul Tol's muted scheme: readable with colour-vision deficiencies,
#: and none is the black or vermillion of the threshold lines).
TRIAL_COLOURS = (
    "#332288", "#44AA99", "#CC6677", "#117733", "#88CCEE",
    "#882255", "#999933", "#AA4499", "#DDCC77", "#6699CC",
)  # fmt: skip
#: Threshold sets: the one in force solid black, the compared one dashed vermillion.
SET_STYLES = (("#000000", "solid"), ("#D55E00", "dash"))
#: Margins (px): the title and subtitle above, the x axis title and the legend below.
TOP_PX, BOTTOM_PX = 80, 110
EVENT_NAMES = {Pair.STAIR_ASCENT: "MHF", Pair.STAIR_DESCENT: "HS", Pair.SIT: "THR entry"}
FEATURE_AXIS = {
    Pair.STAIR_ASCENT: "θ (deg); ICF-1 = θ at MHF",
    Pair.STAIR_DESCENT: "ICF-2 = θ(MHF) − θ(HS) (deg)",
    Pair.SIT: "θ̇ (deg/s); ICF-3 at THR entry",
}


@dataclass(frozen=True)
class Instance:
    """One labelled transition cut out of its trial; times count from the label."""

    trial_id: int
    label_time_s: float
    time_s: FloatArray
    angle_deg: FloatArray
    velocity_deg_s: FloatArray
    #: Events of the rule's kind in the window: time from the label, θ there, their ICF.
    event_time_s: FloatArray
    event_angle_deg: FloatArray
    event_value: FloatArray
    #: Which of those is the transition cycle's (``icf_observations``), if any.
    cycle: int | None


def overlay_figure(
    instances: Sequence[Instance],
    transition: Transition,
    threshold_lines: Sequence[tuple[str, float]],
    *,
    title: str,
    subtitle: str,
    thr_band_deg: tuple[float, float],
    meta: dict[str, Any],
) -> Figure:
    """Each instance's curve(s) aligned at its label, its rule's feature marked, thresholds."""
    pair = transition.pair
    rows = 1 if pair is Pair.STAIR_ASCENT else 2
    fig = make_subplots(rows=rows, cols=1, shared_xaxes=True, vertical_spacing=0.08)
    trial_ids = list(dict.fromkeys(i.trial_id for i in instances))
    colour = {t: TRIAL_COLOURS[k % len(TRIAL_COLOURS)] for k, t in enumerate(trial_ids)}
    shown: set[int] = set()
    for inst in instances:
        _curves(fig, inst, pair, colour[inst.trial_id], legend=inst.trial_id not in shown)
        shown.add(inst.trial_id)
    for trial_id in trial_ids:
        mine = [i for i in instances if i.trial_id == trial_id]
        _markers(fig, mine, transition, colour[trial_id], rows=rows)
    if pair is Pair.SIT:
        fig.add_hrect(
            y0=thr_band_deg[0], y1=thr_band_deg[1], row=1, col=1, fillcolor=NEUTRAL,
            opacity=0.2, line_width=0, layer="below", name="THR band",
        )  # fmt: skip
    # the second row spans what it draws and every threshold: θ̇ curves (sit) or ICF-2 points
    second_row = [
        v
        for i in instances
        for v in (i.velocity_deg_s if pair is Pair.SIT else i.event_value).tolist()
    ]
    for n, (name, value) in enumerate(threshold_lines):
        _threshold_line(fig, transition, rows, name, value, n)
    fig.add_vline(x=0, line={"color": NEUTRAL, "dash": "dot", "width": 1}, layer="below")
    fig.update_yaxes(title_text="θ (deg)", row=1, col=1)
    if rows == 2:
        fig.update_yaxes(
            title_text=FEATURE_AXIS[pair],
            range=padded_range([*second_row, *(v for _, v in threshold_lines)]),
            row=2,
            col=1,
        )
    else:
        fig.update_yaxes(title_text=FEATURE_AXIS[pair], row=1, col=1)
    fig.update_xaxes(title_text=f"time from the {transition.value} label (s)", row=rows, col=1)
    fig.update_xaxes(range=[-meta["window_s"], meta["window_s"]])
    height_px = 460 if rows == 1 else 640
    laid_out(
        fig, title, meta, height=height_px, hovermode="closest",
        # under the figure, 60 px below the plot area (clear of the axis title): beside it,
        # the legend took half of a 1024 px panel
        legend={"orientation": "h", "x": 0, "xanchor": "left", "yanchor": "top",
                "y": -60 / (height_px - TOP_PX - BOTTOM_PX)},
    )  # fmt: skip
    fig.update_layout(
        title={"subtitle": {"text": subtitle}, "yref": "container", "y": 1, "yanchor": "top",
               "pad": {"t": 12}},
        margin={"t": TOP_PX, "r": 20, "b": BOTTOM_PX, "l": 60},
    )  # fmt: skip
    return figure_json(fig)


def _curves(fig: go.Figure, inst: Instance, pair: Pair, colour: str, *, legend: bool) -> None:
    """θ of one instance (and θ̇ below it, for the sit pair): legend once per trial."""
    group = f"trial {inst.trial_id}"
    hover = f"trial {inst.trial_id}, label at {inst.label_time_s:.2f} s"
    signals = [(1, inst.angle_deg)]
    if pair is Pair.SIT:
        signals.append((2, inst.velocity_deg_s))
    for row, values in signals:
        fig.add_scatter(
            x=finite_list(inst.time_s),
            y=finite_list(values),
            name=group,
            mode="lines",
            line={"color": colour, "width": 1.2},
            opacity=0.8,
            legendgroup=group,
            showlegend=legend and row == 1,
            hovertext=hover,
            hoverinfo="text+x+y",
            row=row,
            col=1,
        )


def _markers(
    fig: go.Figure, mine: Sequence[Instance], transition: Transition, colour: str, *, rows: int
) -> None:
    """One trial's events of the rule's kind: the transition cycle's large, the others small."""
    pair, icf = transition.pair, ICF_OF[transition].value
    event = EVENT_NAMES[pair]
    u = unit(transition)
    trial_id = mine[0].trial_id
    group = f"trial {trial_id}"
    cycle_x, cycle_y, cycle_text, other_x, other_y, on_theta_x, on_theta_y = ([] for _ in range(7))
    for inst in mine:
        for k, (t, angle, value) in enumerate(
            zip(inst.event_time_s, inst.event_angle_deg, inst.event_value, strict=True)
        ):
            y = value  # ICF-1 is θ itself: on the θ row of the stair-ascent pair
            on_theta_x.append(t)
            on_theta_y.append(angle)
            if k == inst.cycle:
                cycle_x.append(t)
                cycle_y.append(y)
                cycle_text.append(
                    f"trial {trial_id}, label at {inst.label_time_s:.2f} s<br>"
                    f"{transition.value} cycle: {icf} = {value:.2f} {u} at {event} {t:+.2f} s"
                )
            else:
                other_x.append(t)
                other_y.append(y)
    feature_row = rows
    fig.add_scatter(
        x=finite_list(other_x), y=finite_list(other_y), name=f"{group}: other {event}s",
        mode="markers", marker={"color": colour, "size": 6, "symbol": "circle-open"},
        legendgroup=group, showlegend=False, hoverinfo="x+y", row=feature_row, col=1,
    )  # fmt: skip
    fig.add_scatter(
        x=finite_list(cycle_x), y=finite_list(cycle_y), name=f"{group}: {icf} of the cycle",
        mode="markers",
        marker={"color": colour, "size": 11, "symbol": "diamond",
                "line": {"color": "white", "width": 1}},
        legendgroup=group, showlegend=False, hovertext=cycle_text, hoverinfo="text",
        row=feature_row, col=1,
    )  # fmt: skip
    if rows == 2:  # where on θ the event happened (the band entry, the heel strike)
        fig.add_scatter(
            x=finite_list(on_theta_x), y=finite_list(on_theta_y), name=f"{group}: {event} on θ",
            mode="markers", marker={"color": colour, "size": 5, "symbol": "circle-open"},
            legendgroup=group, showlegend=False, hoverinfo="x+y", row=1, col=1,
        )  # fmt: skip


def _threshold_line(
    fig: go.Figure, transition: Transition, row: int, name: str, value: float, n: int
) -> None:
    """A horizontal threshold line on the feature's row, its value written at its right end."""
    colour, dash = SET_STYLES[n % len(SET_STYLES)]
    k = row
    text = f"{transition.value} {value:.2f} {unit(transition)}"
    fig.add_shape(
        type="line", x0=0, x1=1, y0=value, y1=value, xref=f"x{axis_id(k)} domain",
        yref=f"y{axis_id(k)}", name=f"{name}: {text}", showlegend=True,
        legendgroup=f"threshold-{n}", line={"color": colour, "dash": dash, "width": 2},
    )  # fmt: skip
    fig.add_annotation(
        x=1 if n == 0 else 0, y=value, xref=f"x{axis_id(k)} domain", yref=f"y{axis_id(k)}",
        text=text, name=f"{name}: {transition.value}", showarrow=False,
        xanchor="right" if n == 0 else "left", yanchor="bottom",
        font={"size": 12, "color": colour}, bgcolor="rgba(255,255,255,0.9)",
        bordercolor=colour, borderwidth=1, borderpad=2,
    )  # fmt: skip
