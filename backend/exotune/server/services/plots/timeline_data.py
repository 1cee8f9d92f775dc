"""What the timeline of a trial draws, computed once per trial state and kept for zooming.

A review page re-requests the timeline for every zoom or pan window. Loading and replaying
a long recording (30 min at 500 Hz: 900 000 samples) costs far more than cutting a window
out of it, so the last few analyses are kept in memory, keyed by everything they depend
on: the database, the trial, its stored chunks, its label revision and the thresholds.
A new chunk, a label edit or other thresholds make a new key; nothing is ever stale.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ....core.accuracy import TrialAccuracy
from ....core.events import EventStream
from ....core.explain import Explanation, explain
from ....core.pipeline import process_trial
from ....core.signals import thigh_velocity
from ....core.trial import Trial
from ....core.types import MODES, ThresholdSet
from ...db.models import SampleChunkRow, SubjectRow, TrialRow
from ...errors import ConflictError, InvalidInputError
from ...lru import Lru
from ..samples import active_labels, core_trial, load_samples
from ..trial_rows import time_origin_s
from .common import FloatArray

#: Analyses kept (each holds the trial's arrays: about 35 MB for 900 000 samples).
CACHE_SIZE = 2


@dataclass(frozen=True, eq=False)
class TimelineData:
    """A trial's signals, events, mode rows, accuracy, disagreements and the FSM's decisions."""

    core: Trial
    velocity_deg_s: FloatArray
    events: EventStream
    rows: dict[str, npt.NDArray[Any] | None]
    accuracy: TrialAccuracy | None
    disagreements: list[dict[str, Any]]
    #: Every event the FSM judged and, when labelled, why each transition was missed or not.
    explanation: Explanation
    #: Where the trial's times count from (``trial_rows.time_origin_s``; the samples' time base).
    origin_s: float


_cache: Lru[TimelineData] = Lru(CACHE_SIZE)


def timeline_data(
    session: Session, *, trial: TrialRow, subject: SubjectRow, thresholds: ThresholdSet
) -> TimelineData:
    """The trial analysed with ``thresholds``: from the cache when nothing changed since."""
    count, last_seq = session.execute(
        select(func.count(), func.max(SampleChunkRow.seq)).where(
            SampleChunkRow.trial_id == trial.id
        )
    ).one()
    key = (
        str(session.get_bind().engine.url),
        trial.id,
        trial.started_at.isoformat(),
        count,
        last_seq,
        trial.label_revision,
        json.dumps(thresholds.to_dict(), sort_keys=True),
    )
    found = _cache.get(key)
    if found is not None:
        return found
    data = _analyse(session, trial=trial, subject=subject, thresholds=thresholds)
    _cache.put(key, data)
    return data


def _analyse(
    session: Session, *, trial: TrialRow, subject: SubjectRow, thresholds: ThresholdSet
) -> TimelineData:
    samples = load_samples(session, trial=trial)
    if len(samples["time_s"]) < 2:
        raise ConflictError(f"Trial {trial.id} has no samples yet to plot.")
    labels = active_labels(session, trial_id=trial.id)
    metadata = {"subject": subject.code, "sample_rate_hz": repr(trial.sample_rate_hz)}
    core = core_trial(samples, labels, metadata=metadata, name=f"trial {trial.id}")
    try:
        processed = process_trial(core, thresholds)
    except ValueError as exc:
        raise InvalidInputError(f"Trial {trial.id} cannot be plotted: {exc}.") from None
    velocity = core.thigh_velocity_deg_s
    if velocity is None:  # what the detectors used (detect_events)
        cutoff = thresholds.detector.velocity_cutoff_hz
        velocity = thigh_velocity(core.thigh_angle_deg, core.sample_rate_hz, cutoff)
    timeline = processed.timeline(thresholds)
    replayed = timeline.mode_per_sample()
    device = samples.get("fsm_mode")
    gt = core.mode if labels else None
    rows = {
        "labels (GT)": gt,
        "FSM replay": replayed,
        "device FSM": None if device is None else np.where(np.isfinite(device), device, -1),
    }
    origin = time_origin_s(trial, float(core.time_s[0]))
    assert origin is not None  # the trial has samples
    relative = core.time_s - origin
    return TimelineData(
        core=core,
        velocity_deg_s=velocity,
        events=processed.events,
        rows=rows,
        accuracy=processed.accuracy(thresholds) if labels else None,
        disagreements=[] if gt is None else disagreements(relative, gt, replayed),
        explanation=explain(core, processed.events, thresholds, timeline),
        origin_s=origin,
    )


def disagreements(
    time_s: FloatArray, gt: npt.NDArray[Any], fsm: npt.NDArray[Any]
) -> list[dict[str, Any]]:
    """The intervals of the whole trial where a labelled mode differs from the FSM's.

    Each is ``{"t0", "t1", "gt", "fsm"}``: times as in ``time_s`` (``t1`` is the first
    sample where they agree again, or the last sample) and the two modes (``Mode`` values)
    at ``t0``.
    A labelled transition the FSM detects late is a short one; a missed one lasts until
    the FSM catches up. Unlabelled samples (before the first label) never disagree.
    """
    gt, fsm = np.asarray(gt, dtype=np.int64), np.asarray(fsm, dtype=np.int64)
    differ = (gt >= 0) & (gt != fsm)
    edges = np.diff(np.concatenate(([0], differ.astype(np.int8), [0])))
    starts, stops = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    names = [m.value for m in MODES]
    last = len(time_s) - 1
    return [
        {
            "t0": float(time_s[a]),
            "t1": float(time_s[min(b, last)]),
            "gt": names[int(gt[a])],
            "fsm": names[int(fsm[a])] if fsm[a] >= 0 else None,
        }
        for a, b in zip(starts.tolist(), stops.tolist(), strict=True)
    ]
