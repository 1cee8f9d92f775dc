"""A subject's figures: the ICF values against the thresholds, and the threshold history."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import plotly.graph_objects as go
from plotly.subplots import make_subplots
from sqlalchemy.orm import Session

from ....core.pipeline import IcfObservations, icf_observations, process_trial
from ....core.types import EXO_MODELS, ICF, ICF_OF, TRANSITIONS, ThresholdSet, Transition
from ...db.models import ThresholdSetRow
from ...errors import ConflictError, InvalidInputError
from ...serialization import finite_list
from ..evaluation import subject_trials
from ..subjects import get_subject
from ..threshold_sets import emails_of, list_sets
from .common import (
    MODE_COLOURS,
    MODE_NAMES,
    NEUTRAL,
    Figure,
    add_note,
    axis_id,
    counted,
    figure_json,
    grid_cell,
    laid_out,
    padded_range,
    plot_thresholds,
    transition_colour,
    unit,
)

ICF_AXIS: dict[ICF, str] = {
    ICF.MHF_ANGLE: "ICF-1: θ at MHF (deg)",
    ICF.MHF_MINUS_HS: "ICF-2: θ(MHF) − θ(HS) (deg)",
    ICF.THR_VELOCITY: "ICF-3: θ̇ at THR entry (deg/s)",
}


# -- ICF distributions -------------------------------------------------------------------


def subject_icf(
    session: Session,
    *,
    subject_id: int,
    threshold_set_id: int | None = None,
    compare_threshold_set_id: int | None = None,
) -> Figure:
    """The ICF values of a subject's transition cycles and steady events, with thresholds."""
    subject = get_subject(session, subject_id=subject_id)
    thresholds, used = plot_thresholds(session, subject=subject, threshold_set_id=threshold_set_id)
    sets = [("current", thresholds, used)]
    if compare_threshold_set_id is not None:
        other = plot_thresholds(session, subject=subject, threshold_set_id=compare_threshold_set_id)
        sets.append(("new", *other))
    loaded = subject_trials(session, subject=subject)
    if not loaded:
        raise ConflictError(
            f"Subject {subject.code} has no labelled trials: import or label trials first."
        )
    try:  # events come with the band and detector settings of the first set
        processed = [process_trial(core, thresholds) for _, core in loaded]
    except ValueError as exc:
        raise InvalidInputError(
            f"The trials of {subject.code} cannot be processed: {exc}."
        ) from None
    found = {t: icf_observations(processed, t) for t in TRANSITIONS}
    lines = [(f"{role}: {u['caption']}", th) for role, th, u in sets]
    meta = {
        "subject": subject.code,
        "trial_ids": [row.id for row, _ in loaded],
        "threshold_sets": [{k: u[k] for k in ("id", "source", "caption")} for _, _, u in sets],
    }
    trials = counted(len(loaded), "labelled trial")
    title = f"ICF values of {subject.code} ({trials}) and thresholds"
    return icf_figure(found, lines, title=title, meta=meta)


#: How the threshold sets' lines are drawn, in order (current, new): colour and dash.
LINE_STYLES = (("#000000", "dash"), ("#D55E00", "dot"), ("#56B4E9", "dashdot"))
#: Where each set's value sits on its line, inside the panel: the first at the top, the
#: second at the bottom (two close values never collide, nor does either with the titles).
LABEL_PLACES = ((1.0, "top"), (0.0, "bottom"), (0.5, "middle"))
#: Room (in category units) above and below the two strips for the threshold values.
LABEL_ROOM = 0.45


def icf_figure(
    observations_by_transition: dict[Transition, IcfObservations],
    threshold_lines: Sequence[tuple[str, ThresholdSet]],
    *,
    title: str,
    meta: dict[str, Any],
) -> Figure:
    """Strip plots per transition (cycles vs steady events) with vertical threshold lines.

    Each line's value is written on it, horizontally, inside its panel; each x axis spans
    the values and every threshold with a margin, so a line is never on the axis edge.
    Category names take two lines ("steady stair descent", "(n=25)"): on one they ran into
    the left panel's points in a 1024 px window.
    """
    titles = []
    for t in TRANSITIONS:
        sign = ">" if t.lower_bounded else "<"
        titles.append(f"{t.value}: switches when {ICF_OF[t].value} {sign} threshold")
    # The right column's category names sit in the gap: wide enough for them in 1024 px.
    fig = make_subplots(
        rows=3, cols=2, subplot_titles=titles, vertical_spacing=0.14, horizontal_spacing=0.16
    )
    for t in TRANSITIONS:
        row, col, k = grid_cell(t)
        obs = observations_by_transition[t]
        categories = []
        for values, label, mode in (
            (obs.negatives, f"steady {MODE_NAMES[t.source]}", t.source),
            (obs.positives, f"{t.value} cycles", t.target),
        ):
            category = f"{label}<br>(n={len(values)})"  # two lines: narrower
            categories.append(category)
            fig.add_box(
                x=finite_list(values),
                y=[category] * len(values),
                name=f"{t.value}: {label}",
                orientation="h",
                boxpoints="all",
                jitter=0.5,
                pointpos=0,
                showlegend=False,
                marker={"color": MODE_COLOURS[mode], "size": 5, "opacity": 0.7},
                line={"color": MODE_COLOURS[mode], "width": 1},
                fillcolor="rgba(0,0,0,0)",
                hoveron="points",
                row=row,
                col=col,
            )
        for n, (name, thresholds) in enumerate(threshold_lines):
            _threshold_line(fig, t, k, name, thresholds[t], n)
        x_range = padded_range(  # room for half a value's box beside a line at the end
            [*obs.negatives, *obs.positives, *(th[t] for _, th in threshold_lines)], margin=0.12
        )
        fig.update_xaxes(title_text=ICF_AXIS[obs.icf], range=x_range, row=row, col=col)
        fig.update_yaxes(  # both rows, also an empty one; room for the values above and below
            type="category",
            categoryorder="array",
            categoryarray=categories,
            range=[-0.5 - LABEL_ROOM, len(categories) - 0.5 + LABEL_ROOM],
            row=row,
            col=col,
        )
        if not len(obs.positives) and not len(obs.negatives):
            add_note(fig, "no events", f"x{axis_id(k)} domain", f"y{axis_id(k)} domain")
    return figure_json(
        laid_out(fig, title, meta, height=900, legend={"orientation": "h", "y": -0.08})
    )


def _threshold_line(
    fig: go.Figure, transition: Transition, k: int, name: str, value: float, n: int
) -> None:
    """Set ``n``'s threshold in subplot ``k``: a vertical line with its value written on it."""
    colour, dash = LINE_STYLES[n % len(LINE_STYLES)]
    fig.add_shape(
        type="line",
        x0=value,
        x1=value,
        y0=0,
        y1=1,
        xref=f"x{axis_id(k)}",
        yref=f"y{axis_id(k)} domain",
        name=name,
        showlegend=k == 1,
        legendgroup=name,
        line={"color": colour, "dash": dash, "width": 2},
    )
    y, anchor = LABEL_PLACES[n % len(LABEL_PLACES)]
    fig.add_annotation(
        x=value,
        y=y,
        xref=f"x{axis_id(k)}",
        yref=f"y{axis_id(k)} domain",
        text=f"{value:.4g} {unit(transition)}",
        name=f"{name}: {transition.value}",
        showarrow=False,
        xanchor="center",
        yanchor=anchor,
        font={"size": 12, "color": colour},
        bgcolor="rgba(255,255,255,0.9)",
        bordercolor=colour,
        borderwidth=1,
        borderpad=2,
        hovertext=f"{name}: {transition.value} = {value:.4g} {unit(transition)}",
    )


# -- threshold history -------------------------------------------------------------------

STATUS_SYMBOLS = {
    "proposed": "circle-open",
    "approved": "circle",
    "superseded": "square",
    "rejected": "x",
}


def threshold_history(session: Session, *, subject_id: int) -> Figure:
    """Each of the six thresholds over the subject's threshold-set versions, by status."""
    subject = get_subject(session, subject_id=subject_id)
    rows = list_sets(session, subject_id=subject.id)[::-1]  # oldest first
    emails = emails_of(session, (i for r in rows for i in (r.created_by, r.decided_by)))
    versions = [_version_view(r, emails) for r in rows]
    defaults = ThresholdSet.default(subject.exo_model) if subject.exo_model in EXO_MODELS else None
    meta = {"subject": subject.code, "versions": [v["version"] for v in versions]}
    title = f"Threshold history of {subject.code} ({counted(len(rows), 'version')})"
    return history_figure(versions, defaults, title=title, meta=meta)


def _version_view(row: ThresholdSetRow, emails: dict[int, str]) -> dict[str, Any]:
    who = "system" if row.created_by is None else emails[row.created_by]
    text = f"v{row.version} {row.status}, {row.source_method}"
    if row.tuning_job_id is not None:
        text += f" (job {row.tuning_job_id})"
    text += f"<br>proposed {row.created_at:%Y-%m-%d %H:%M} UTC by {who}"
    if row.decided_at is not None:
        decider = "system" if row.decided_by is None else emails[row.decided_by]
        verb = {"rejected": "rejected"}.get(row.status, "approved")
        text += f"<br>{verb} {row.decided_at:%Y-%m-%d %H:%M} UTC by {decider}"
        if row.decision_meaning:
            text += f": {row.decision_meaning}"
    return {
        "version": row.version,
        "status": row.status,
        "thresholds": dict(row.document.get("thresholds", {})),
        "hover": text,
    }


def _value_text(transition: Transition, value: float | None) -> str:
    if value is None:
        return f"{transition.value}: not in this set"
    return f"{transition.value} = {value:.4g} {unit(transition)}"


def history_figure(
    versions: Sequence[dict[str, Any]],
    defaults: ThresholdSet | None,
    *,
    title: str,
    meta: dict[str, Any],
) -> Figure:
    """3 × 2 panels (one per transition): value per version, marker by status, Table I dashed."""
    fig = make_subplots(
        rows=3,
        cols=2,
        shared_xaxes=True,
        vertical_spacing=0.1,
        subplot_titles=[t.value for t in TRANSITIONS],
    )
    x = [v["version"] for v in versions]
    for t in TRANSITIONS:
        row, col, k = grid_cell(t)
        y = [v["thresholds"].get(t.value) for v in versions]
        fig.add_scatter(
            x=x,
            y=y,
            name=t.value,
            mode="lines",
            line={"color": transition_colour(t), "width": 1},
            showlegend=False,
            hoverinfo="skip",
            row=row,
            col=col,
        )
        for status, symbol in STATUS_SYMBOLS.items():
            pick = [i for i, v in enumerate(versions) if v["status"] == status]
            if not pick:
                continue
            fig.add_scatter(
                x=[x[i] for i in pick],
                y=[y[i] for i in pick],
                name=status,
                mode="markers",
                marker={
                    "symbol": symbol,
                    "size": 10,
                    "color": transition_colour(t),
                    "line": {"width": 2, "color": transition_colour(t)},
                },
                hovertext=[f"{versions[i]['hover']}<br>{_value_text(t, y[i])}" for i in pick],
                hoverinfo="text",
                legendgroup=status,
                showlegend=k == 1,
                row=row,
                col=col,
            )
        if defaults is not None:
            fig.add_shape(
                type="line",
                x0=0,
                x1=1,
                y0=defaults[t],
                y1=defaults[t],
                xref=f"x{axis_id(k)} domain",
                yref=f"y{axis_id(k)}",
                name="Table I default",
                showlegend=k == 1,
                line={"color": NEUTRAL, "dash": "dash", "width": 1},
            )
        shown = [*y, *([] if defaults is None else [defaults[t]])]  # the default not on the edge
        fig.update_yaxes(
            title_text=f"threshold ({unit(t)})", range=padded_range(shown), row=row, col=col
        )
    fig.update_xaxes(title_text="version", tickmode="linear", dtick=1, row=3)
    if not versions:
        add_note(fig, "no threshold sets yet: only the Table I defaults")
    return figure_json(laid_out(fig, title, meta, height=760))
