"""Why the FSM switched or not, on the trial timeline: threshold ticks and the explanations' JSON.

Each decision of the FSM (``core.explain``) is drawn on the signal its feature is read
from, at the event that fed it:

- ICF-1 (θ at MHF) on the θ row: a tick at the threshold (W-SA in walk, SA-W in stair
  ascent) at the MHF's time, and a dotted line from θ at the MHF to it.
- ICF-2 (θ at the swing's MHF − θ at the heel strike) on the θ row too, as the θ at the
  heel strike the rule compares with: ``θ(MHF) − threshold``, a tick at the heel strike and a
  dotted line from θ there (W-SD fires when θ at the heel strike is below the tick, SD-W when
  it is above).
- ICF-3 (θ̇ at THR entry) on the θ̇ row: a tick at the threshold (W-S, S-W) at the entry.

The dotted line is the margin: how far the event's value was from switching. Every tick's
hover text is the decision in words. Times count from the trial's start (``origin``).
"""

from __future__ import annotations

import math
from typing import Any

import plotly.graph_objects as go

from ....core.events import EventKind
from ....core.explain import Decision, Explanation, Finding, mode_name
from ....core.types import ICF
from .common import ANGLE, VELOCITY

#: Tick colours: the set shown (near-black), the set it is compared with (blue, Okabe–Ito).
SHOWN_COLOUR, COMPARE_COLOUR = "#222222", "#0072B2"
_KIND_NAMES = {
    EventKind.MHF: "MHF",
    EventKind.HS: "HS",
    EventKind.THR_UP: "THR_UP",
    EventKind.THR_DOWN: "THR_DOWN",
}


def _num(value: float) -> float | None:
    return value if math.isfinite(value) else None


def decision_json(d: Decision, origin: float) -> dict[str, Any]:
    """One decision as JSON (times from the trial's start)."""
    return {
        "t": d.time_s - origin,
        "event_t": d.event_time_s - origin,
        "kind": _KIND_NAMES[d.kind],
        "state": d.state.value,
        "transition": d.transition.value,
        "icf": d.icf.value,
        "value": _num(d.value),
        "threshold": d.threshold,
        "fires_above": d.fires_above,
        "fired": d.fired,
        "inputs": [
            {"kind": _KIND_NAMES[e.kind], "t": e.time_s - origin, "angle_deg": e.angle_deg}
            for e in d.inputs
        ],
        "text": d.text(origin),
    }


def finding_json(f: Finding, origin: float) -> dict[str, Any]:
    """One finding as JSON: outcome, the change, times, the one-line text and its decisions."""
    return {
        "outcome": f.outcome.value,
        "transition": None if f.transition is None else f.transition.value,
        "from": f.source.value,
        "to": f.target.value,
        "t": f.time_s - origin,
        "switch_t": None if f.switch_time_s is None else f.switch_time_s - origin,
        "window": [f.window_s[0] - origin, f.window_s[1] - origin],
        "text": f.text(origin),
        "decisions": [decision_json(d, origin) for d in f.decisions],
    }


def in_window(explanation: Explanation, origin: float, lo: float, hi: float) -> list[Decision]:
    """The decisions whose event or judgement lies in ``[lo, hi]`` (times from the start)."""
    return [
        d
        for d in explanation.decisions
        if lo <= d.event_time_s - origin <= hi or lo <= d.time_s - origin <= hi
    ]


def explanation_json(
    explanation: Explanation, origin: float, lo: float, hi: float
) -> dict[str, Any]:
    """The decisions in the window and the findings of the whole trial, as JSON."""
    return {
        "decisions": [decision_json(d, origin) for d in in_window(explanation, origin, lo, hi)],
        "explanations": [finding_json(f, origin) for f in explanation.findings],
    }


def _tick(d: Decision) -> tuple[int, float, float, float] | None:
    """(row, time, tick value, value the margin starts from) of a decision; None if undrawable."""
    if d.icf is ICF.MHF_ANGLE:
        mhf = d.inputs[0]
        return 1, mhf.time_s, d.threshold, mhf.angle_deg
    if d.icf is ICF.MHF_MINUS_HS:
        if len(d.inputs) < 2 or not math.isfinite(d.value):
            return None  # no MHF of this swing: nothing to compare θ at the heel strike with
        mhf, hs = d.inputs
        return 1, hs.time_s, mhf.angle_deg - d.threshold, hs.angle_deg
    return 2, d.event_time_s, d.threshold, d.value


def add_threshold_ticks(
    fig: go.Figure,
    decisions: list[Decision],
    origin: float,
    *,
    caption: str,
    colour: str,
    group: str,
) -> None:
    """Ticks at the threshold in force and dotted margins, on the θ and θ̇ rows."""
    for row, feature in ((1, ANGLE), (2, VELOCITY)):
        drawn = [(d, tick) for d in decisions if (tick := _tick(d)) is not None and tick[0] == row]
        x = [t - origin for _, (_, t, _, _) in drawn]
        y = [level for _, (_, _, level, _) in drawn]
        hover = [
            f"{caption}<br>{d.text(origin)}<br>"
            + (f"fired: → {mode_name(d.transition.target)}" if d.fired else "did not fire")
            for d, _ in drawn
        ]
        fig.add_scatter(
            x=x,
            y=y,
            name=f"threshold on {feature} ({caption})",
            mode="markers",
            marker={
                "symbol": "line-ew-open",
                "size": 18,
                "color": colour,
                "line": {"width": 3, "color": colour},
            },
            hovertext=hover,
            hoverinfo="text",
            legendgroup=group,
            legendgrouptitle_text=f"thresholds: {caption}",
            row=row,
            col=1,
        )
        margin_x: list[float | None] = []
        margin_y: list[float | None] = []
        for (_, (_, _, level, start)), x0 in zip(drawn, x, strict=True):
            if math.isfinite(start) and math.isfinite(level):
                margin_x += [x0, x0, None]
                margin_y += [start, level, None]
        fig.add_scatter(
            x=margin_x,
            y=margin_y,
            name=f"margin on {feature} ({caption})",
            mode="lines",
            line={"color": colour, "width": 1, "dash": "dot"},
            hoverinfo="skip",
            legendgroup=group,
            row=row,
            col=1,
        )
