"""The device twin's desired state: the signed threshold document, the session, the trial.

*Desired* (docs/device-channel.md, section 2) is computed from the database here (the API
keeps what it read until a change: push/twin_cache.py; :func:`changes_since` says which
devices a committed change may concern): the approved set of the subject of the device's
newest session that has not ended, as a document signed by the server (the exoskeleton's
Table I defaults as version 0 when the subject has none), plus that session's recording
trial.
The document is deterministic (``issued_at`` is the latest of the approval, the session
start and the last change of the subject's code; Ed25519 signatures are deterministic), so
the same state always yields the same bytes and the same ETag.

Only an approved set that is inside Ω and made for the device's exoskeleton is ever
signed. Anything else is refused: logged, audited once per set and device
(``threshold_set.signing_refused``), and the defaults are served instead.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ...core.types import ThresholdSet
from ...device import document as documents
from ..db.models import (
    AuditEventRow,
    DeviceRow,
    ExplorationGrantRow,
    SubjectRow,
    ThresholdSetRow,
    TrialRow,
    UserRow,
    VisitSessionRow,
)
from . import audit, exploration, set_documents
from .signing import SigningKey

log = logging.getLogger(__name__)

REFUSED = "threshold_set.signing_refused"


@dataclass(frozen=True)
class Desired:
    """One device's desired state, as served, with what the device list shows of it."""

    body: dict[str, Any]  # {"threshold_set": doc | None, "session_id": …, "active_trial": …}
    etag: str
    version: int | None  # the threshold set's version, if one is desired
    document_hash: str | None  # what the device reports once it applied the document
    valid_until: datetime | None = None  # a served single-trial document's not_after


def etag_of(desired: dict[str, Any]) -> str:
    """A quoted hash of the canonical JSON of ``desired``."""
    text = json.dumps(
        desired, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )
    return '"' + hashlib.sha256(text.encode("ascii")).hexdigest()[:32] + '"'


def current_session(session: Session, *, device_id: int) -> VisitSessionRow | None:
    """The device's newest session that has not ended."""
    return session.scalar(
        select(VisitSessionRow)
        .where(VisitSessionRow.device_id == device_id, VisitSessionRow.ended_at.is_(None))
        .order_by(VisitSessionRow.started_at.desc(), VisitSessionRow.id.desc())
        .limit(1)
    )


def desired_state(session: Session, *, device: DeviceRow, key: SigningKey) -> Desired:
    """The device's desired state now (refusals are audited in the caller's transaction)."""
    visit = current_session(session, device_id=device.id)
    document = None
    active_trial = None
    if visit is not None:
        document = _threshold_document(session, device=device, visit=visit, key=key)
        trial = session.scalar(
            select(TrialRow)
            .where(TrialRow.session_id == visit.id, TrialRow.status == "recording")
            .order_by(TrialRow.number.desc())
            .limit(1)
        )
        if trial is not None:
            active_trial = {"id": trial.id, "session_id": visit.id, "number": trial.number}
    body = {
        "threshold_set": document,
        "session_id": visit.id if visit is not None else None,
        "active_trial": active_trial,
    }
    valid_until = None
    if visit is not None and active_trial is not None:  # only while that trial records
        single_trial = exploration.in_force_document(
            session, visit=visit, trial_id=active_trial["id"], key=key
        )
        if single_trial is not None:
            body["exploration"] = single_trial
            valid_until = datetime.fromisoformat(single_trial["scope"]["single_trial"]["not_after"])
    return Desired(
        body=body,
        etag=etag_of(body),
        version=document["version"] if document else None,
        document_hash=documents.document_hash(document) if document else None,
        valid_until=valid_until,
    )


def _threshold_document(
    session: Session, *, device: DeviceRow, visit: VisitSessionRow, key: SigningKey
) -> dict[str, Any]:
    """The signed document of the approved set of the session's subject, else its defaults."""
    found = session.execute(
        select(ThresholdSetRow, SubjectRow, UserRow.email)
        .join(SubjectRow, SubjectRow.id == ThresholdSetRow.subject_id)
        .outerjoin(UserRow, UserRow.id == ThresholdSetRow.decided_by)
        .where(ThresholdSetRow.subject_id == visit.subject_id, ThresholdSetRow.status == "approved")
        .order_by(ThresholdSetRow.version.desc())
        .limit(1)
    ).first()
    if found is None:
        return key.sign(_defaults(session, device=device, visit=visit))
    row, subject, approver = found
    try:
        return key.sign(_unsigned(row, subject, approver, device=device, visit=visit))
    except (ValueError, TypeError) as exc:  # out of Ω, wrong model, not JSON-safe
        _refuse(session, row=row, device=device, reason=str(exc))
        return key.sign(_defaults(session, device=device, visit=visit))


def _defaults(session: Session, *, device: DeviceRow, visit: VisitSessionRow) -> dict[str, Any]:
    """The exoskeleton's Table I defaults for this session's subject (version 0).

    Served when the subject has no approved set (or its set cannot be signed), so a device
    that ran another subject's set before this session never keeps it (issue 17 #6): the
    document is issued at the session's start, after anything the previous subject's
    session issued, so the device's ordering rule takes it; a later approval (version ≥ 1)
    replaces it as any newer version does.
    """
    subject = session.get_one(SubjectRow, visit.subject_id)
    return set_documents.unsigned(
        subject=subject,
        device=device,
        version=documents.DEFAULTS_VERSION,
        set_id=None,
        thresholds=ThresholdSet.default(device.exo_model),
        approved_by=None,
        approved_at=None,
        meaning=f"no threshold set is approved for {subject.code}: the Table I defaults",
        issued_at=_issued_at(visit.started_at, subject.code_changed_at),
    )


def _issued_at(*moments: datetime | None) -> str:
    """The latest of these moments: the document is issued no earlier than what it shows.

    The device orders documents of another subject code by ``issued_at`` (section 1, rule
    5), so a renamed subject's document is issued at the rename (issue 17, finding F6).
    """
    return audit.format_time(max(m for m in moments if m is not None))


def _unsigned(
    row: ThresholdSetRow,
    subject: SubjectRow,
    approver: str | None,
    *,
    device: DeviceRow,
    visit: VisitSessionRow,
) -> dict[str, Any]:
    """The document to sign; ValueError says why this set must not be signed for this device."""
    if row.status != "approved":  # the query asks for approved sets; never sign anything else
        raise ValueError(f"the set is {row.status}, not approved")
    if row.decided_at is None or approver is None:
        raise ValueError("the approval has no recorded approver or time")
    return set_documents.unsigned(
        subject=subject,
        device=device,
        version=row.version,
        set_id=row.id,
        thresholds=set_documents.fitting(row.document, device),  # Ω and model, checked again
        approved_by=approver,
        approved_at=audit.format_time(row.decided_at),
        meaning=row.decision_meaning or "",
        issued_at=_issued_at(row.decided_at, visit.started_at, subject.code_changed_at),
    )


def _refuse(session: Session, *, row: ThresholdSetRow, device: DeviceRow, reason: str) -> None:
    """Log and audit (once per set, device and reason) that a set was not signed.

    Called on every read of the twin (a long-poll re-reads it every second), so the error
    is logged only the first time, with the audit entry.
    """
    after = {"device_serial": device.serial, "version": row.version, "reason": reason}
    earlier = session.scalars(
        select(AuditEventRow.after).where(
            AuditEventRow.action == REFUSED,
            AuditEventRow.entity_type == "threshold_set",
            AuditEventRow.entity_id == str(row.id),
        )
    )
    if any(entry == after for entry in earlier):
        return
    log.error(
        "not signing threshold set %s (version %s) for device %s: %s",
        row.id,
        row.version,
        device.serial,
        reason,
    )
    audit.record(
        session,
        actor="system",
        action=REFUSED,
        entity_type="threshold_set",
        entity_id=row.id,
        after=after,
    )


#: What audit entries of these entities change: no device's desired state.
UNRELATED_ENTITIES = frozenset({"user", "tuning_job", "label", "personalization_run"})
#: More new audit entries than this at once: every device is told to look again.
MAX_CHANGES = 1000


@dataclass(frozen=True)
class Changes:
    """What was committed after an audit entry: the newest entry, the devices it may concern."""

    last_id: int
    device_ids: frozenset[int]
    every_device: bool = False


def audit_watermark(session: Session) -> int:
    """The newest audit entry's id (0 for an empty log)."""
    return session.scalar(select(func.max(AuditEventRow.id))) or 0


def changes_since(session: Session, *, after_id: int) -> Changes:
    """The devices whose desired state the changes audited after ``after_id`` may concern.

    Every change of what a device is served (an approval or a rejection, a session, a
    trial, a rename, an exploration grant, a token rotation, an import) is audited in its
    own transaction, and the audit chain's lock is held until the commit, so ids grow in
    the order of the commits: nothing committed is ever behind the watermark. An entry of
    an entity this function does not know concerns every device.
    """
    rows = session.execute(
        select(AuditEventRow.id, AuditEventRow.entity_type, AuditEventRow.entity_id)
        .where(AuditEventRow.id > after_id)
        .order_by(AuditEventRow.id)
        .limit(MAX_CHANGES + 1)
    ).all()
    if not rows:
        return Changes(after_id, frozenset())
    if len(rows) > MAX_CHANGES:
        return Changes(audit_watermark(session), frozenset(), every_device=True)
    found: set[int] = set()
    for _id, entity_type, entity_id in rows:
        if entity_type in UNRELATED_ENTITIES:
            continue
        devices = _devices_of_entity(session, entity_type, entity_id)
        if devices is None:
            return Changes(rows[-1].id, frozenset(), every_device=True)
        found.update(devices)
    return Changes(rows[-1].id, frozenset(found))


def _devices_of_entity(
    session: Session, entity_type: str, entity_id: str | None
) -> list[int] | None:
    """The devices an audited entity's change may concern; None: any device."""
    try:
        key = int(entity_id or "")
    except ValueError:
        return None
    if entity_type == "device":
        return [key]
    if entity_type == "session":
        return device_of_session(session, session_id=key)
    if entity_type == "trial":
        return device_of_trial(session, trial_id=key)
    if entity_type == "subject":
        return devices_following(session, subject_id=key)
    if entity_type == "threshold_set":
        subject_id = session.scalar(
            select(ThresholdSetRow.subject_id).where(ThresholdSetRow.id == key)
        )
        return [] if subject_id is None else devices_following(session, subject_id=subject_id)
    if entity_type == "exploration_grant":
        session_id = session.scalar(
            select(ExplorationGrantRow.session_id).where(ExplorationGrantRow.id == key)
        )
        return [] if session_id is None else device_of_session(session, session_id=session_id)
    return None


def devices_following(session: Session, *, subject_id: int) -> list[int]:
    """The devices whose current session is of this subject (their desired set is its set)."""
    candidates = session.scalars(
        select(VisitSessionRow.device_id)
        .where(
            VisitSessionRow.subject_id == subject_id,
            VisitSessionRow.ended_at.is_(None),
            VisitSessionRow.device_id.is_not(None),
        )
        .distinct()
    )
    following = []
    for device_id in candidates:
        if device_id is None:
            continue
        visit = current_session(session, device_id=device_id)
        if visit is not None and visit.subject_id == subject_id:
            following.append(device_id)
    return following


def device_of_session(session: Session, *, session_id: int) -> list[int]:
    """The device of a session, as a list (empty for a session without a device)."""
    device_id = session.scalar(
        select(VisitSessionRow.device_id).where(VisitSessionRow.id == session_id)
    )
    return [] if device_id is None else [device_id]


def device_of_trial(session: Session, *, trial_id: int) -> list[int]:
    """The device of a trial's session, as a list (empty without one)."""
    device_id = session.scalar(
        select(VisitSessionRow.device_id)
        .join(TrialRow, TrialRow.session_id == VisitSessionRow.id)
        .where(TrialRow.id == trial_id)
    )
    return [] if device_id is None else [device_id]
