"""Trial queries every service needs: a trial by id, its chunk seqs and their gaps.

A leaf of the services: the session lifecycle (``sessions``), evaluation, tuning jobs,
personalization runs and the scoreboard all read trials through it, and it imports none
of them (``sessions`` calls exploration and run endings, which reach the evaluation).
"""

from __future__ import annotations

import math
from collections.abc import Collection

from sqlalchemy import Select, func, select
from sqlalchemy.orm import Session

from ..db.models import SampleChunkRow, TrialRow, VisitSessionRow
from ..errors import ConflictError
from .common import get_or_404


def get_trial(session: Session, *, trial_id: int) -> TrialRow:
    """The trial with this id, or 404."""
    return get_or_404(session, TrialRow, trial_id, "trial")


#: A trial's ``file_metadata`` key (and an exported trial file's metadata line) that names where
#: its times count from, in the samples' own time base.
TIME_ORIGIN_KEY = "time_origin_s"
#: How far before its first sample an imported file's named start is believed (s).
MAX_NAMED_LEAD_S = 3600.0


def time_origin_s(trial: TrialRow, first_sample_s: float | None) -> float | None:
    """Where a trial's times count from, in its samples' time base (s); None without either.

    One time base for the live page, the review, the exports and the report (docs/api.md,
    "Trial time"): a trial recorded live counts from its start, the moment it was started
    (the live page's clock), or from its first sample when that came earlier (a device clock
    ahead of the server's, or a test device whose times start at 0). An imported trial counts
    from the start its file names (``time_origin_s``, written by exotune's export of a live
    trial) when that lies up to an hour before its first sample, else from its first sample.
    """
    if trial.status == "imported":
        start = _named_start((trial.file_metadata or {}).get(TIME_ORIGIN_KEY))
        if start is not None and first_sample_s is not None:
            if not first_sample_s - MAX_NAMED_LEAD_S <= start <= first_sample_s:
                start = None  # a named start after the samples, or far before them: not believed
    else:
        start = trial.started_at.timestamp()
    candidates = [t for t in (start, first_sample_s) if t is not None]
    return min(candidates) if candidates else None


def _named_start(value: object) -> float | None:
    """A file's ``time_origin_s`` metadata (a text line, or a number) as a finite float."""
    if isinstance(value, bool) or not isinstance(value, str | int | float):
        return None
    try:
        number = float(value)
    except ValueError:
        return None
    return number if math.isfinite(number) else None


def seq_ranges(seqs: list[int]) -> list[dict[str, int]]:
    """Sorted seqs as runs ``{first, last}`` without gaps."""
    runs: list[dict[str, int]] = []
    for seq in seqs:
        if runs and seq == runs[-1]["last"] + 1:
            runs[-1]["last"] = seq
        else:
            runs.append({"first": seq, "last": seq})
    return runs


MAX_MISSING_SEQS = 10_000


def missing_seqs(seqs: list[int], *, limit: int = MAX_MISSING_SEQS) -> list[int]:
    """The first ``limit`` seqs from 0 to the highest received one that never arrived.

    ``seqs`` is sorted. The limit bounds the answer: one chunk with seq 2³¹ - 1 would
    otherwise make it two billion seqs long (``received_seqs`` still shows every gap).
    """
    missing: list[int] = []
    expected = 0
    for seq in seqs:
        if seq > expected:
            missing.extend(range(expected, min(seq, expected + limit - len(missing))))
            if len(missing) >= limit:
                break
        expected = seq + 1
    return missing


def trials_of_subject(subject_id: int) -> Select[TrialRow]:
    """Query of every trial of a subject, across its sessions, in id order."""
    return (
        select(TrialRow)
        .join(VisitSessionRow, VisitSessionRow.id == TrialRow.session_id)
        .where(VisitSessionRow.subject_id == subject_id)
        .order_by(TrialRow.id)
    )


def trials_missing_chunks(session: Session, trial_ids: Collection[int]) -> set[int]:
    """The trials among ``trial_ids`` with a gap in their chunk seqs (a chunk never arrived).

    Seqs are unique per trial and start at 0, so a trial is complete when it holds
    highest seq + 1 chunks, and has a gap when it holds at most highest seq: one grouped
    query for any number of trials.
    """
    if not trial_ids:
        return set()
    query = (
        select(SampleChunkRow.trial_id)
        .where(SampleChunkRow.trial_id.in_(list(trial_ids)))
        .group_by(SampleChunkRow.trial_id)
        .having(func.count() <= func.max(SampleChunkRow.seq))  # no arithmetic: seq may be 2³¹ - 1
    )
    return set(session.scalars(query))


def require_every_chunk(session: Session, *, trial: TrialRow, what: str) -> None:
    """409 naming the missing chunks (the first ten) when the trial has gaps in its seqs."""
    seqs = list(
        session.scalars(
            select(SampleChunkRow.seq)
            .where(SampleChunkRow.trial_id == trial.id)
            .order_by(SampleChunkRow.seq)
        )
    )
    gaps = missing_seqs(seqs)
    if gaps:
        shown = ", ".join(map(str, gaps[:10])) + (" …" if len(gaps) > 10 else "")
        raise ConflictError(
            f"Trial {trial.id} is missing chunks {shown}: {what} needs every chunk."
        )
