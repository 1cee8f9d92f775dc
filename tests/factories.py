"""Hand-built inputs shared by the unit tests: event streams and labelled trials."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from exotune.core.events import EventStream
from exotune.core.pipeline import ProcessedTrial
from exotune.core.trial import Trial


def event_stream(
    index: npt.ArrayLike,
    kind: npt.ArrayLike,
    value: npt.ArrayLike,
    *,
    n_samples: int,
    sample_rate_hz: float = 100.0,
    time_s: npt.ArrayLike | None = None,
) -> EventStream:
    """Events at sample ``index`` (one ``kind`` for all or one per event), θ = 0, GRF ref 1."""
    idx = np.asarray(index, dtype=np.int64)
    return EventStream(
        index=idx,
        time_s=idx / sample_rate_hz if time_s is None else np.asarray(time_s, dtype=np.float64),
        kind=np.broadcast_to(np.asarray(kind, dtype=np.int8), idx.shape).copy(),
        value=np.broadcast_to(np.asarray(value, dtype=np.float64), idx.shape).copy(),
        angle_deg=np.zeros(len(idx)),
        n_samples=n_samples,
        grf_reference=1.0,
    )


def no_events(n_samples: int) -> EventStream:
    """An empty event stream of a trial of ``n_samples`` samples."""
    return event_stream([], [], [], n_samples=n_samples)


def labelled_trial(labels: Sequence[int], *, name: str, sample_rate_hz: float = 100.0) -> Trial:
    """A trial with ground-truth mode codes ``labels``, θ = 0 and GRF = 0 throughout."""
    n = len(labels)
    return Trial(
        time_s=np.arange(n) / sample_rate_hz,
        thigh_angle_deg=np.zeros(n),
        grf=np.zeros(n),
        mode=np.asarray(labels, dtype=np.int8),
        name=name,
    )


def processed(
    labels: Sequence[int],
    index: npt.ArrayLike = (),
    kind: npt.ArrayLike = (),
    value: npt.ArrayLike = (),
    *,
    name: str,
    sample_rate_hz: float = 100.0,
) -> ProcessedTrial:
    """``labelled_trial(labels)`` with the events (index, kind, value) over its samples."""
    events = event_stream(index, kind, value, n_samples=len(labels), sample_rate_hz=sample_rate_hz)
    return ProcessedTrial(labelled_trial(labels, name=name, sample_rate_hz=sample_rate_hz), events)
