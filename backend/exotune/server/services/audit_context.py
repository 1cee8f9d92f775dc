"""What an audit entry concerns: its subject (pseudonymous code) and the trial or job it is of.

The audit log stores an entity as ``(entity_type, entity_id)`` only. For a page of entries,
``contexts`` resolves them in one query (a ``UNION ALL`` of one small select per entity
type, each a join up to the subject), never one query per entry:

=====================  ==========================================================
entity type            subject via                       trial / tuning job
=====================  ==========================================================
``subject``            itself                            —
``session``            the session's subject             —
``trial``              its session's subject             itself
``label``              its trial's session's subject     its trial
``threshold_set``      its subject                       the job that proposed it
``tuning_job``         its subject                       itself
``personalization_run`` its subject                      —
``exploration_grant``  its session's subject             its trial (once bound)
=====================  ==========================================================

Users and devices concern no subject. An entry whose row no longer exists resolves to nothing.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Integer, String, literal, null, select, union_all
from sqlalchemy.orm import Session

from ..db.models import (
    AuditEventRow,
    ExplorationGrantRow,
    LabelRow,
    PersonalizationRunRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
    TuningJobRow,
    VisitSessionRow,
)


@dataclass(frozen=True)
class EntryContext:
    """The subject an entry concerns, and the trial or tuning job that has a page for it."""

    subject_id: int | None = None
    subject_code: str | None = None
    trial_id: int | None = None
    tuning_job_id: int | None = None


NO_CONTEXT = EntryContext()


def _none() -> Any:
    return null().cast(Integer)


def _selects(ids: dict[str, list[int]]) -> list[Any]:
    """One select per entity type on the page: (type, id, subject id, code, trial, job)."""
    s, v, t = SubjectRow, VisitSessionRow, TrialRow

    def row(kind: str, key: Any, trial: Any, job: Any) -> list[Any]:
        return [
            literal(kind, String).label("kind"),
            key.label("key"),
            s.id.label("subject_id"),
            s.code.label("subject_code"),
            trial.label("trial_id"),
            job.label("tuning_job_id"),
        ]

    builders: dict[str, Callable[[], Any]] = {
        "subject": lambda: select(*row("subject", s.id, _none(), _none())).where(
            s.id.in_(ids["subject"])
        ),
        "session": lambda: (
            select(*row("session", v.id, _none(), _none()))
            .join(s, s.id == v.subject_id)
            .where(v.id.in_(ids["session"]))
        ),
        "trial": lambda: (
            select(*row("trial", t.id, t.id, _none()))
            .join(v, v.id == t.session_id)
            .join(s, s.id == v.subject_id)
            .where(t.id.in_(ids["trial"]))
        ),
        "label": lambda: (
            select(*row("label", LabelRow.id, t.id, _none()))
            .join(t, t.id == LabelRow.trial_id)
            .join(v, v.id == t.session_id)
            .join(s, s.id == v.subject_id)
            .where(LabelRow.id.in_(ids["label"]))
        ),
        "threshold_set": lambda: (
            select(
                *row("threshold_set", ThresholdSetRow.id, _none(), ThresholdSetRow.tuning_job_id)
            )
            .join(s, s.id == ThresholdSetRow.subject_id)
            .where(ThresholdSetRow.id.in_(ids["threshold_set"]))
        ),
        "tuning_job": lambda: (
            select(*row("tuning_job", TuningJobRow.id, _none(), TuningJobRow.id))
            .join(s, s.id == TuningJobRow.subject_id)
            .where(TuningJobRow.id.in_(ids["tuning_job"]))
        ),
        "personalization_run": lambda: (
            select(*row("personalization_run", PersonalizationRunRow.id, _none(), _none()))
            .join(s, s.id == PersonalizationRunRow.subject_id)
            .where(PersonalizationRunRow.id.in_(ids["personalization_run"]))
        ),
        "exploration_grant": lambda: (
            select(
                *row(
                    "exploration_grant",
                    ExplorationGrantRow.id,
                    ExplorationGrantRow.trial_id,
                    _none(),
                )
            )
            .join(v, v.id == ExplorationGrantRow.session_id)
            .join(s, s.id == v.subject_id)
            .where(ExplorationGrantRow.id.in_(ids["exploration_grant"]))
        ),
    }
    return [build() for kind, build in builders.items() if ids.get(kind)]


def contexts(session: Session, events: Iterable[AuditEventRow]) -> dict[int, EntryContext]:
    """The context of each entry that concerns a subject, by entry id (one query)."""
    events = list(events)
    ids: dict[str, list[int]] = {}
    for event in events:
        if event.entity_id is not None and event.entity_id.isdecimal():
            ids.setdefault(event.entity_type, []).append(int(event.entity_id))
    selects = _selects({kind: sorted(set(found)) for kind, found in ids.items()})
    if not selects:
        return {}
    found = {
        (kind, key): EntryContext(subject_id, code, trial_id, job_id)
        for kind, key, subject_id, code, trial_id, job_id in session.execute(union_all(*selects))
    }
    return {
        event.id: found[(event.entity_type, int(event.entity_id))]
        for event in events
        if event.entity_id is not None
        and event.entity_id.isdecimal()
        and (event.entity_type, int(event.entity_id)) in found
    }
