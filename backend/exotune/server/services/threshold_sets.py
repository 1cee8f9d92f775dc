"""Threshold sets of a subject: versions, manual proposals, approval (a signature) and rejection.

Versions count per subject (1, 2, …); the subject's *current version* is the highest one
("0" with none) and is what ``If-Match`` must name when approving. An approved set is
immutable: approval supersedes the previously approved set in the same transaction, and
no service changes an approved set's document.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ...core.types import ThresholdSet, Transition
from .. import authz
from ..db.base import utcnow
from ..db.models import SubjectRow, ThresholdSetRow, UserRow
from ..errors import AppError, ConflictError, ForbiddenError, InvalidInputError
from . import audit, set_verdicts
from .common import get_or_404
from .set_verdicts import NOT_OFFERED
from .subjects import get_subject

APPROVAL_MEANING = "approved for use"


class PreconditionRequiredError(AppError):
    """The request must say which version it is based on (``If-Match``)."""

    status_code = 428


class PreconditionFailedError(AppError):
    """The version the request is based on is no longer current."""

    status_code = 412


class NotAcknowledgedError(ConflictError):
    """A set not offered for approval, without an acknowledgement of exactly what it lacks.

    Its writes are kept: the refused attempt's audit entry is the only one (``approve``
    writes nothing before the check).
    """

    keep_writes = True

    def __init__(self, message: str, *, missing: list[str], extra: list[str]) -> None:
        super().__init__(message)
        self.missing, self.extra = missing, extra


def snapshot(row: ThresholdSetRow) -> dict[str, Any]:
    """What the audit log records of a threshold set."""
    return {
        "subject_id": row.subject_id,
        "version": row.version,
        "status": row.status,
        "source_method": row.source_method,
        "tuning_job_id": row.tuning_job_id,
        "thresholds": row.document.get("thresholds"),
        "decision_meaning": row.decision_meaning,
    }


def current_version(session: Session, *, subject_id: int) -> int:
    """The subject's highest threshold-set version (0 with none)."""
    found = session.scalar(
        select(func.max(ThresholdSetRow.version)).where(ThresholdSetRow.subject_id == subject_id)
    )
    return int(found or 0)


def approved_set(session: Session, *, subject_id: int) -> ThresholdSetRow | None:
    """The subject's approved threshold set, if any (what the device channel serves)."""
    return session.scalar(
        select(ThresholdSetRow).where(
            ThresholdSetRow.subject_id == subject_id, ThresholdSetRow.status == "approved"
        )
    )


def base_thresholds(session: Session, *, subject: SubjectRow) -> ThresholdSet:
    """The subject's approved thresholds, else the Table I defaults of its exoskeleton."""
    row = approved_set(session, subject_id=subject.id)
    if row is not None:
        return ThresholdSet.from_dict(row.document)
    try:
        return ThresholdSet.default(subject.exo_model)
    except ValueError:
        raise InvalidInputError(
            f"Subject {subject.code} wears a {subject.exo_model!r} exoskeleton, which has no "
            "Table I defaults: send a full threshold document (with exo_model)."
        ) from None


def list_sets(
    session: Session, *, subject_id: int, limit: int | None = None, offset: int = 0
) -> list[ThresholdSetRow]:
    """The subject's threshold sets, newest version first."""
    get_subject(session, subject_id=subject_id)
    return list(
        session.scalars(
            select(ThresholdSetRow)
            .where(ThresholdSetRow.subject_id == subject_id)
            .order_by(ThresholdSetRow.version.desc())
            .limit(limit)
            .offset(offset)
        )
    )


def emails_of(session: Session, user_ids: Iterable[int | None]) -> dict[int, str]:
    """User id → email for these ids, in one query (ids of deleted users are absent)."""
    ids = {i for i in user_ids if i is not None}
    if not ids:
        return {}
    return {
        int(uid): str(email)
        for uid, email in session.execute(
            select(UserRow.id, UserRow.email).where(UserRow.id.in_(ids))
        )
    }


def _fields(row: ThresholdSetRow, emails: dict[int, str]) -> dict[str, Any]:
    """The fields of ``ThresholdSetOut`` (its validation aliases: document, decision_meaning)."""
    return {
        "id": row.id,
        "subject_id": row.subject_id,
        "version": row.version,
        "status": row.status,
        "source_method": row.source_method,
        "tuning_job_id": row.tuning_job_id,
        "document": row.document,
        "metrics": row.metrics,
        "created_by": row.created_by,
        "created_by_email": emails.get(row.created_by) if row.created_by is not None else None,
        "created_at": row.created_at,
        "decided_by": row.decided_by,
        "decided_by_email": emails.get(row.decided_by) if row.decided_by is not None else None,
        "decided_at": row.decided_at,
        "decision_meaning": row.decision_meaning,
    }


def set_views(session: Session, rows: Sequence[ThresholdSetRow]) -> list[dict[str, Any]]:
    """Threshold sets as the API shows them, with who proposed and decided them (one query)."""
    emails = emails_of(session, [i for row in rows for i in (row.created_by, row.decided_by)])
    return [_fields(row, emails) for row in rows]


def set_view(session: Session, row: ThresholdSetRow) -> dict[str, Any]:
    """One threshold set as the API shows it."""
    return set_views(session, [row])[0]


def _in_omega(thresholds: ThresholdSet) -> ThresholdSet:
    """The set, if every device-facing value lies in the safe envelope (Ω, band, detector)."""
    problems = thresholds.out_of_bounds()
    if problems:
        raise InvalidInputError(
            "Thresholds outside the search space Ω: " + "; ".join(problems) + "."
        )
    outside = thresholds.envelope_problems()
    if outside:
        raise InvalidInputError(
            "Settings outside the safe envelope (docs/architecture.md §2.10): "
            + "; ".join(outside)
            + "."
        )
    return thresholds


def parse_document(
    session: Session, *, subject: SubjectRow, document: dict[str, Any]
) -> ThresholdSet:
    """A full threshold document, or ``{thresholds: {…}}`` over the subject's current set."""
    if "exo_model" in document:
        try:
            thresholds = ThresholdSet.from_dict(document)
        except ValueError as exc:
            raise InvalidInputError(f"Not a valid threshold document: {exc}.") from None
        if thresholds.exo_model != subject.exo_model:
            raise InvalidInputError(
                f"The document is for a {thresholds.exo_model!r} exoskeleton but subject "
                f"{subject.code} wears a {subject.exo_model!r} one."
            )
        return _in_omega(thresholds)
    raw = document.get("thresholds") or {}
    updates: dict[Transition, float] = {}
    for name, value in raw.items():
        try:
            updates[Transition(name)] = float(value)
        except ValueError:
            names = ", ".join(t.value for t in Transition)
            raise InvalidInputError(f"Unknown transition {name!r}; use one of {names}.") from None
    if not updates:
        raise InvalidInputError("Send at least one threshold, e.g. {'thresholds': {'W-S': 20}}.")
    return _in_omega(base_thresholds(session, subject=subject).with_values(updates))


def add_proposed(
    session: Session,
    *,
    subject: SubjectRow,
    thresholds: ThresholdSet,
    source_method: str,
    actor: str,
    created_by: int | None = None,
    tuning_job_id: int | None = None,
    metrics: dict[str, Any] | None = None,
) -> ThresholdSetRow:
    """Store a proposed set as the subject's next version and audit it."""
    row = ThresholdSetRow(
        subject_id=subject.id,
        version=current_version(session, subject_id=subject.id) + 1,
        status="proposed",
        document=thresholds.to_dict(),
        source_method=source_method,
        tuning_job_id=tuning_job_id,
        metrics=metrics or {},
        created_by=created_by,
    )
    session.add(row)
    session.flush()
    audit.record(
        session,
        actor=actor,
        action="threshold_set.proposed",
        entity_type="threshold_set",
        entity_id=row.id,
        after=snapshot(row),
    )
    return row


def propose_manual(
    session: Session, *, subject_id: int, document: dict[str, Any], user: UserRow
) -> ThresholdSetRow:
    """Propose a manual threshold set (validated against Ω), judged on the subject's trials."""
    subject = get_subject(session, subject_id=subject_id)
    thresholds = parse_document(session, subject=subject, document=document)
    metrics = set_verdicts.judge_set(
        session,
        subject=subject,
        thresholds=thresholds,
        base_row=approved_set(session, subject_id=subject.id),
        at="proposal",
    )
    return add_proposed(
        session,
        subject=subject,
        thresholds=thresholds,
        source_method="manual",
        actor=audit.actor_of(user=user),
        created_by=user.id,
        metrics=metrics,
    )


def _judge_unjudged(session: Session, row: ThresholdSetRow, *, actor: str) -> None:
    """Give a set without a verdict of this server's one now (set_verdicts), audited."""
    subject = session.get_one(SubjectRow, row.subject_id)
    base_row = approved_set(session, subject_id=subject.id)
    if not set_verdicts.needs_judging(row, base_row, subject):
        return
    try:
        thresholds = ThresholdSet.from_dict(row.document)
    except ValueError as exc:
        raise InvalidInputError(f"Threshold set {row.id} cannot be approved: {exc}.") from None
    judged = set_verdicts.judge_set(
        session, subject=subject, thresholds=thresholds, base_row=base_row, at="approval"
    )
    row.metrics = row.metrics | judged
    session.flush()
    audit.record(
        session,
        actor=actor,
        action="threshold_set.judged",
        entity_type="threshold_set",
        entity_id=row.id,
        after={k: judged[k] for k in ("offered", "reason", "approve_despite", "judged")},
    )


def _require_proposed(row: ThresholdSetRow) -> None:
    if row.status != "proposed":
        raise ConflictError(
            f"Threshold set {row.id} is {row.status}; only a proposed set can be approved."
        )


def get_set(session: Session, *, set_id: int) -> ThresholdSetRow:
    """The threshold set with this id, or 404."""
    return get_or_404(session, ThresholdSetRow, set_id, "threshold set")


def _lock_subject(session: Session, subject_id: int) -> None:
    # PostgreSQL: row lock, so two approvals of one subject run one after the other.
    # SQLite has one writer at a time; the version check below runs inside that writer.
    session.execute(select(SubjectRow.id).where(SubjectRow.id == subject_id).with_for_update())


def parse_if_match(value: str | None) -> int:
    """The version named by an ``If-Match`` header (``3`` or ``"3"``); 428 when absent."""
    if value is None or not value.strip():
        raise PreconditionRequiredError(
            "Send If-Match with the subject's current threshold-set version "
            "(the ETag of GET /subjects/{id}/threshold-sets)."
        )
    text = value.strip().removeprefix("W/").strip('"')
    if not text.isdigit():
        raise InvalidInputError(f"If-Match must be a version number, got {value!r}.")
    return int(text)


def approve(
    session: Session,
    *,
    set_id: int,
    user: UserRow,
    password: str,
    meaning: str,
    if_match: int,
    approve_despite: Sequence[str] | None = None,
) -> ThresholdSetRow:
    """Approve a proposed set (signed by the user's password); supersede the approved one.

    A set without a verdict of this server's is judged first (:mod:`.set_verdicts`). A set
    that is not offered (``metrics.offered`` false) is approved only when ``approve_despite``
    names exactly what it is approved despite (:func:`despite`).
    """
    row = get_set(session, set_id=set_id)
    actor = audit.actor_of(user=user)
    try:
        authz.require_signature(user, password)
    except ForbiddenError:  # the refusal is kept in the trail (keep_writes)
        audit.record(
            session,
            actor=actor,
            action="threshold_set.approval_refused",
            entity_type="threshold_set",
            entity_id=row.id,
            after={"reason": "wrong password"},
        )
        raise
    _require_proposed(row)
    _judge_unjudged(session, row, actor=actor)  # slow (every labelled trial): before the lock
    _lock_subject(session, row.subject_id)
    current = current_version(session, subject_id=row.subject_id)
    if if_match != current:
        raise PreconditionFailedError(
            f"If-Match names version {if_match} but the subject's current version is {current}: "
            "someone approved or proposed a newer set in between; reload and decide again."
        )
    _require_proposed(row)
    previous = approved_set(session, subject_id=row.subject_id)
    if "judged" in row.metrics and row.metrics["judged"].get("against") != set_verdicts.against(
        previous, session.get_one(SubjectRow, row.subject_id)
    ):
        raise ConflictError(
            f"Threshold set {row.id} was judged against another approved set than the one in "
            "use now (someone approved a set meanwhile); approve it again to judge it anew."
        )
    if previous is not None and previous.version > row.version:
        raise ConflictError(
            f"Version {previous.version} of this subject is approved already; "
            f"approving the older version {row.version} would replace newer thresholds."
        )
    try:
        ThresholdSet.from_dict(row.document).validate()
    except ValueError as exc:
        raise InvalidInputError(f"Threshold set {row.id} cannot be approved: {exc}.") from None
    try:
        confirmed = despite(row, approve_despite)
    except NotAcknowledgedError as exc:  # the attempt is kept in the trail, nothing else
        audit.record(
            session,
            actor=actor,
            action="threshold_set.approval_refused",
            entity_type="threshold_set",
            entity_id=row.id,
            after={
                "reason": "not offered and not acknowledged",
                "not_acknowledged": exc.missing,
                "not_required": exc.extra,
            },
        )
        raise
    before = snapshot(row)
    now = utcnow()
    superseded = None
    if previous is not None:
        superseded = snapshot(previous)
        previous.status = "superseded"
        session.flush()  # the old approved set goes first
    row.status, row.decided_by, row.decided_at = "approved", user.id, now
    if confirmed:
        meaning += "; approved despite: " + "; ".join(confirmed)
    row.decision_meaning = meaning
    session.flush()
    audit.record(
        session,
        actor=actor,
        action="threshold_set.approved",
        entity_type="threshold_set",
        entity_id=row.id,
        before=before | {"superseded": superseded},
        after=snapshot(row)
        | {"superseded_set_id": previous.id if previous else None, "despite": confirmed},
    )
    return row


def despite(row: ThresholdSetRow, acknowledged: Sequence[str] | None) -> list[str]:
    """What approving ``row`` is despite: [] for a set offered as is, or one without a verdict.

    A set that is not offered (its tuning job's proof found it worse, or no better, on
    trials it did not train on) is approved only when ``acknowledged`` names every phrase of
    its ``metrics.approve_despite``, no more and no fewer (in any order); a stale or partial
    acknowledgement is refused, and so is one for a set with nothing to acknowledge.
    """
    offered = row.metrics.get("offered")
    why = str(row.metrics.get("reason") or "Not offered.").removeprefix(NOT_OFFERED)
    required = [str(p) for p in row.metrics.get("approve_despite") or [why.rstrip(".")]]
    given = list(acknowledged or [])
    if offered is not False:  # offered, or no verdict (manual, imported, older jobs)
        if given:
            raise ConflictError(
                f"Threshold set {row.id} is not one to approve despite anything: "
                + (_offered_by(row) if offered else "it has no verdict. ")
                + "Approve it without approve_despite."
            )
        return []
    if sorted(given) == sorted(required):
        return required
    each = "each regression" if row.metrics.get("regressions") else "that you approve it despite"
    stale = "The acknowledgement does not name this set's regressions exactly. " if given else ""
    raise NotAcknowledgedError(
        f"{stale}This set is not offered for approval: {why} To approve it anyway, confirm "
        f"{each}: " + "; ".join(required) + ".",
        missing=[p for p in required if p not in given],
        extra=[p for p in given if p not in required],
    )


def _offered_by(row: ThresholdSetRow) -> str:
    judged_here = "judged" in row.metrics or row.tuning_job_id is None
    return (
        "its verdict offers it as it is. "
        if judged_here
        else ("its tuning job offered it as it is. ")
    )


def reject(session: Session, *, set_id: int, user: UserRow, reason: str) -> ThresholdSetRow:
    """Reject a proposed set, with the reason."""
    row = get_set(session, set_id=set_id)
    if row.status != "proposed":
        raise ConflictError(
            f"Threshold set {row.id} is {row.status}; only a proposed set can be rejected."
        )
    before = snapshot(row)
    row.status, row.decided_by, row.decided_at = "rejected", user.id, utcnow()
    row.decision_meaning = reason
    session.flush()
    audit.record(
        session,
        actor=audit.actor_of(user=user),
        action="threshold_set.rejected",
        entity_type="threshold_set",
        entity_id=row.id,
        before=before,
        after=snapshot(row),
    )
    return row
