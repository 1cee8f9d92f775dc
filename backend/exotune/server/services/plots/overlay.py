"""A subject's trials overlaid at one kind of labelled transition (issue 20).

Every labelled instance of the transition in the chosen trials is cut out ``± window_s``
around its label and drawn aligned at the label (t = 0), one colour per trial. The feature
the transition's rule judges is marked on each curve where the core finds it: the ICF of
the instance's transition cycle, as :func:`~exotune.core.pipeline.icf_observations` takes
it (the value statistics-based tuning and the ICF figure use), and the other events of the
same kind in the window, smaller. The thresholds in force (and a second set, dashed) are
horizontal lines on the feature's axis. Nothing here detects an event: the events are the
core's (``process_trial``), the cycle values ``icf_observations``'s; this module only finds
the event that carries each value, to place its marker.
"""

from __future__ import annotations

import math

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from ....core.events import EventKind
from ....core.pipeline import EVENT_OF_TRANSITION, ProcessedTrial, icf_observations, process_trial
from ....core.signals import thigh_velocity
from ....core.trial import gt_transitions
from ....core.types import ICF_OF, TRANSITIONS, ThresholdSet, Transition
from ...db.models import SubjectRow, TrialRow, VisitSessionRow
from ...errors import ConflictError, InvalidInputError
from ..evaluation import subject_trials
from ..subjects import get_subject
from .common import Figure, FloatArray, counted, plot_thresholds, unit
from .overlay_figure import Instance, overlay_figure

#: The window either side of the label: default and the bounds the endpoint accepts (s).
DEFAULT_WINDOW_S, MIN_WINDOW_S, MAX_WINDOW_S = 3.0, 0.5, 10.0
#: Points per drawn curve at most (a 1 kHz recording's ±10 s is 20 000 samples).
MAX_POINTS_PER_CURVE = 800
#: What ``icf_observations`` takes as a transition cycle's start: this long before the label.
CYCLE_LEAD_S = 0.5


def parse_transition(value: str) -> Transition:
    """The transition named ``value``, or a 422 naming the six."""
    try:
        return Transition(value)
    except ValueError:
        names = ", ".join(t.value for t in TRANSITIONS)
        raise InvalidInputError(f"Unknown transition {value!r}: choose one of {names}.") from None


def parse_trial_ids(value: str | None) -> list[int] | None:
    """``"1,2,3"`` as ids; None or empty: every labelled trial."""
    if value is None or not value.strip():
        return None
    try:
        return sorted({int(part) for part in value.split(",") if part.strip()})
    except ValueError:
        raise InvalidInputError(
            f"trial_ids must be trial ids separated by commas, such as 1,2,3; got {value!r}."
        ) from None


def subject_overlay(
    session: Session,
    *,
    subject_id: int,
    transition: str,
    window_s: float = DEFAULT_WINDOW_S,
    trial_ids: str | None = None,
    threshold_set_id: int | None = None,
    compare_threshold_set_id: int | None = None,
) -> Figure:
    """Overlay the subject's trials at each labelled instance of one transition."""
    kind = parse_transition(transition)
    if not MIN_WINDOW_S <= window_s <= MAX_WINDOW_S:
        raise InvalidInputError(
            f"window_s must lie between {MIN_WINDOW_S:g} and {MAX_WINDOW_S:g} s, got {window_s:g}."
        )
    subject = get_subject(session, subject_id=subject_id)
    wanted = parse_trial_ids(trial_ids)
    if wanted is not None:
        _require_own_trials(session, subject=subject, trial_ids=wanted)
    thresholds, used = plot_thresholds(session, subject=subject, threshold_set_id=threshold_set_id)
    sets = [(used["caption"], thresholds)]
    if compare_threshold_set_id is not None:
        other, other_used = plot_thresholds(
            session, subject=subject, threshold_set_id=compare_threshold_set_id
        )
        sets.append((f"compare: {other_used['caption']}", other))
    loaded = subject_trials(session, subject=subject, trial_ids=wanted)
    instances = []
    for row, core in loaded:
        try:  # events with the band and detector settings of the set in force
            processed = process_trial(core, thresholds)
        except ValueError as exc:
            raise InvalidInputError(f"Trial {row.id} cannot be processed: {exc}.") from None
        velocity = _velocity(processed, thresholds)
        instances += trial_instances(processed, velocity, kind, trial_id=row.id, window_s=window_s)
    if not instances:
        scope = "the chosen trials" if wanted is not None else "its labelled trials"
        raise ConflictError(
            f"Subject {subject.code} has no labelled {kind.value} transition in {scope} "
            f"({counted(len(loaded), 'labelled trial')}): choose another transition or label one."
        )
    n_trials = len({i.trial_id for i in instances})
    summary = summary_text(instances, kind, thresholds[kind])
    meta = {
        "subject": subject.code,
        "transition": kind.value,
        "icf": ICF_OF[kind].value,
        "window_s": window_s,
        "trial_ids": [row.id for row, _ in loaded],
        "n_instances": len(instances),
        "n_trials": n_trials,
        "cycle_icf": [
            {
                "trial_id": i.trial_id,
                "label_time_s": i.label_time_s,
                "value": None if i.cycle is None else float(i.event_value[i.cycle]),
            }
            for i in instances
        ],
        "threshold_sets": [{"caption": name, "value": th[kind]} for name, th in sets],
        "threshold_set": {k: used[k] for k in ("id", "source", "caption")},
        "summary": summary,
    }
    title = (
        f"{subject.code}: {counted(len(instances), kind.value + ' instance')} from "
        f"{counted(n_trials, 'trial')}, aligned at the label"
    )
    subtitle = f"◆ {ICF_OF[kind].value} of each transition cycle; thresholds: {used['caption']}"
    if len(sets) > 1:
        subtitle += f" (solid), {sets[1][0].removeprefix('compare: ')} (dashed)"
    return overlay_figure(
        instances,
        kind,
        [(name, th[kind]) for name, th in sets],
        title=title,
        subtitle=subtitle,
        thr_band_deg=thresholds.thr_band_deg,
        meta=meta,
    )


def _require_own_trials(session: Session, *, subject: SubjectRow, trial_ids: list[int]) -> None:
    """A 422 unless every id is a trial of ``subject``."""
    rows = session.execute(
        select(TrialRow.id, VisitSessionRow.subject_id)
        .join(VisitSessionRow, VisitSessionRow.id == TrialRow.session_id)
        .where(TrialRow.id.in_(trial_ids))
    ).all()
    owner = {int(trial_id): int(owner_id) for trial_id, owner_id in rows}
    foreign = [t for t in trial_ids if owner.get(t) != subject.id]
    if foreign:
        names = ", ".join(str(t) for t in foreign)
        raise InvalidInputError(f"Trial(s) {names} are not trials of subject {subject.code}.")


def _velocity(processed: ProcessedTrial, thresholds: ThresholdSet) -> FloatArray:
    """θ̇ as the detectors used it: the trial's own, else the core's causal estimate."""
    core = processed.trial
    if core.thigh_velocity_deg_s is not None:
        return core.thigh_velocity_deg_s
    cutoff = thresholds.detector.velocity_cutoff_hz
    return thigh_velocity(core.thigh_angle_deg, core.sample_rate_hz, cutoff)


def trial_instances(
    processed: ProcessedTrial,
    velocity_deg_s: FloatArray,
    transition: Transition,
    *,
    trial_id: int,
    window_s: float,
) -> list[Instance]:
    """The labelled instances of ``transition`` in one processed trial, cut ``± window_s``."""
    core, events = processed.trial, processed.events
    if core.mode is None:
        return []
    labels = [g for g in gt_transitions(core.mode, core.time_s) if g.transition is transition]
    if not labels:
        return []
    # The cycle ICF of each label, in label order: icf_observations' positives skip the
    # labels it lists as unmatched.
    found = icf_observations([processed], transition, lead_s=CYCLE_LEAD_S)
    unmatched = {u.time_s for u in found.unmatched}
    values = iter(found.positives.tolist())
    kind: EventKind = EVENT_OF_TRANSITION[transition]  # the core's table: one source
    of_kind = events.of_kind(kind)
    ev_t, ev_angle, ev_value = (
        events.time_s[of_kind],
        events.angle_deg[of_kind],
        events.value[of_kind],
    )
    step = max(1, math.ceil(2 * window_s * core.sample_rate_hz / MAX_POINTS_PER_CURVE))
    out = []
    for label in labels:
        t0 = label.time_s
        cut = np.flatnonzero(np.abs(core.time_s - t0) <= window_s)[::step]
        near = np.flatnonzero(np.abs(ev_t - t0) <= window_s)
        cycle = None
        if t0 not in unmatched:
            value = next(values)
            # the first event of the kind from the cycle's start on that carries the value
            hits = [
                k
                for k, i in enumerate(near.tolist())
                if ev_t[i] >= t0 - CYCLE_LEAD_S and ev_value[i] == value
            ]
            cycle = hits[0] if hits else None
        out.append(
            Instance(
                trial_id=trial_id,
                label_time_s=float(t0),
                time_s=core.time_s[cut] - t0,
                angle_deg=core.thigh_angle_deg[cut],
                velocity_deg_s=velocity_deg_s[cut],
                event_time_s=ev_t[near] - t0,
                event_angle_deg=ev_angle[near],
                event_value=ev_value[near],
                cycle=cycle,
            )
        )
    return out


def summary_text(instances: list[Instance], transition: Transition, threshold: float) -> str:
    """``ICF-1 at the 12 W-SA instances: 41.2–47.9°, below W-SA 50.52° in 12 of 12``."""
    icf = ICF_OF[transition].value
    u = "°/s" if unit(transition) == "deg/s" else "°"
    values = [float(i.event_value[i.cycle]) for i in instances if i.cycle is not None]
    values = [v for v in values if math.isfinite(v)]
    head = f"{icf} at the {counted(len(instances), transition.value + ' instance')}"
    head = head.replace(
        f"the 1 {transition.value} instance", f"the one {transition.value} instance"
    )
    if not values:
        return f"{head}: none found in a transition cycle; {transition.value} {threshold:.2f}{u}."
    lo, hi = min(values), max(values)
    between = " to " if lo < 0 else "–"  # "−75.4 to −57.0", not "−75.4–−57.0"
    span = f"{lo:.1f}{u}" if lo == hi else f"{lo:.1f}{between}{hi:.1f}{u}"
    # the side on which the rule does not fire: below a lower bound, above an upper one
    side = "below" if transition.lower_bounded else "above"
    failing = sum(
        (v <= threshold) if transition.lower_bounded else (v >= threshold) for v in values
    )
    rule = f"{transition.value} {threshold:.2f}{u}"
    text = f"{head}: {span}, {side} {rule} in {failing} of {len(values)}"
    missing = len(instances) - len(values)
    if missing:
        text += f"; {counted(missing, 'instance')} had no {icf} in its transition cycle"
    return text + "."
