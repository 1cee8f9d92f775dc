"""Deciding a proposed threshold set: approval (an electronic signature) and rejection.

A decision is one atomic state change (issue 17, finding 1). The slow work (the password
hash, judging a set without a verdict on every labelled trial) runs first, without a lock,
and so do cheap refusals; then the decision takes the subject's write lock — SQLite:
``BEGIN IMMEDIATE`` before it reads anything more; PostgreSQL: the subject's row
``FOR UPDATE`` — reloads the set under it, checks again, and changes the status with a
conditional ``UPDATE`` (on the status, and for an approval on ``If-Match`` being the
subject's newest version) whose row count must be 1. A unique partial index (migration
0007) keeps one approved set per subject whatever gets past all that.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session, aliased

from ...core.types import EXO_MODELS, ThresholdSet
from .. import authz
from ..db.base import utcnow
from ..db.models import AuthTokenRow, SubjectRow, ThresholdSetRow, TuningJobRow, UserRow
from ..errors import AppError, ConflictError, ForbiddenError, InvalidInputError
from ..settings import Settings
from . import audit, auth, exploration_end, live_proof, personalization_end, set_verdicts
from .set_verdicts import NOT_OFFERED
from .threshold_sets import current_version, get_set, lock_subject, snapshot

REFUSED = "threshold_set.approval_refused"
#: How an approval names a regression of the live verdict (a run's shadow scoreboard).
LIVE_PREFIX = "live: "


class PreconditionRequiredError(AppError):
    """The request must say which version it is based on (``If-Match``)."""

    status_code = 428


class PreconditionFailedError(AppError):
    """The version the request is based on is no longer current."""

    status_code = 412


class NotAcknowledgedError(ConflictError):
    """A set not offered for approval, without an acknowledgement of exactly what it lacks.

    Its writes are kept: the refused attempt's audit entry (and the verdict of a set judged
    by this request) is all ``approve`` has written when it raises this.
    """

    keep_writes = True

    def __init__(self, message: str, *, missing: list[str], extra: list[str]) -> None:
        super().__init__(message)
        self.missing, self.extra = missing, extra


@dataclass(frozen=True)
class SignatureLimits:
    """What counts a signature's password as a login (services/auth.py): session, client, limits."""

    auth_token: AuthTokenRow
    client: str
    settings: Settings

    def kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``auth.reserve_signature`` / ``signature_failed``."""
        return {"auth_token": self.auth_token, "client": self.client, "settings": self.settings}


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


def _reload_locked(session: Session, row: ThresholdSetRow) -> ThresholdSetRow:
    """The set as it is now, under the subject's lock (what was loaded before may be stale)."""
    lock_subject(session, row.subject_id)
    return session.scalars(
        select(ThresholdSetRow)
        .where(ThresholdSetRow.id == row.id)
        .with_for_update()
        .execution_options(populate_existing=True)
    ).one()


def _approved_now(session: Session, subject_id: int) -> ThresholdSetRow | None:
    return session.scalar(
        select(ThresholdSetRow)
        .where(ThresholdSetRow.subject_id == subject_id, ThresholdSetRow.status == "approved")
        .execution_options(populate_existing=True)
    )


def _change_status(
    session: Session,
    row: ThresholdSetRow,
    old: str,
    new: str,
    *,
    newest_version: int | None = None,
    **values: Any,
) -> None:
    """``row.status``: ``old`` → ``new``, only if it is ``old`` (and the version is newest)."""
    statement = update(ThresholdSetRow).where(
        ThresholdSetRow.id == row.id, ThresholdSetRow.status == old
    )
    if newest_version is not None:
        others = aliased(ThresholdSetRow)
        newest = select(func.max(others.version)).where(others.subject_id == row.subject_id)
        statement = statement.where(newest.scalar_subquery() == newest_version)
    result = session.execute(
        statement.values(status=new, **values).execution_options(synchronize_session="fetch")
    )
    if result.rowcount != 1:  # type: ignore[attr-defined]
        raise ConflictError(
            f"Threshold set {row.id} changed while it was being decided; reload and decide again."
        )


def _require_proposed(row: ThresholdSetRow, done: str = "approved") -> None:
    if row.status != "proposed":
        raise ConflictError(
            f"Threshold set {row.id} is {row.status}; only a proposed set can be {done}."
        )


def proposers_of(session: Session, row: ThresholdSetRow) -> set[int]:
    """Who proposed a set: its author here, who started its tuning job, and for an imported
    set its author at the source (by email, when they have an account here too)."""
    found = {row.created_by, _job_starter(session, row)} - {None}
    origin = row.metrics.get("imported") if isinstance(row.metrics, dict) else None
    author = origin.get("created_by") if isinstance(origin, dict) else None
    if isinstance(author, str):
        user_id = session.scalar(select(UserRow.id).where(UserRow.email == author.lower()))
        if user_id is not None:
            found.add(user_id)
    return {int(x) for x in found if x is not None}


def _require_other_signer(
    session: Session, row: ThresholdSetRow, user: UserRow, *, refused: str = REFUSED
) -> None:
    """Refuse (403) a signer who proposed the set: four eyes (setting allow_self_approval)."""
    if user.id not in proposers_of(session, row):
        return
    if row.created_by == user.id:
        how = "proposed it"
    elif _job_starter(session, row) == user.id:
        how = "started the tuning job that proposed it"
    else:
        how = "proposed it where it was exported from"
    audit.record(  # the attempt is kept in the trail (keep_writes)
        session,
        actor=audit.actor_of(user=user),
        action=refused,
        entity_type="threshold_set",
        entity_id=row.id,
        after={"reason": f"the signer {how}"},
    )
    raise ForbiddenError(
        f"You {how}: threshold set {row.id} must be approved by another clinician. "
        "(A lab with one clinician can allow self-approval: EXOTUNE_ALLOW_SELF_APPROVAL=true.)",
        keep_writes=True,
    )


def _job_starter(session: Session, row: ThresholdSetRow) -> int | None:
    job = session.get(TuningJobRow, row.tuning_job_id) if row.tuning_job_id else None
    return None if job is None else job.created_by


def require_current(session: Session, row: ThresholdSetRow, if_match: int) -> None:
    current = current_version(session, subject_id=row.subject_id)
    if if_match != current:
        raise PreconditionFailedError(
            f"If-Match names version {if_match} but the subject's current version is {current}: "
            "someone approved or proposed a newer set in between; reload and decide again."
        )


def _require_approvable(
    session: Session, row: ThresholdSetRow, previous: ThresholdSetRow | None
) -> None:
    if previous is not None and previous.version > row.version:
        raise ConflictError(
            f"Version {previous.version} of this subject is approved already; "
            f"approving the older version {row.version} would replace newer thresholds."
        )
    try:
        proposed = ThresholdSet.from_dict(row.document)
        proposed.validate()
    except ValueError as exc:
        raise InvalidInputError(f"Threshold set {row.id} cannot be approved: {exc}.") from None
    _require_a_change(session, row, proposed, previous)


def _require_a_change(
    session: Session,
    row: ThresholdSetRow,
    proposed: ThresholdSet,
    previous: ThresholdSetRow | None,
) -> None:
    """409 when the set is what the device runs already: signing it would change nothing.

    A job that started before another approval can propose the very values approved since;
    its page then says "0 of 6 thresholds changed" (issue 20).
    """
    if previous is not None:
        if ThresholdSet.from_dict(previous.document) == proposed:
            raise ConflictError(
                f"Version {row.version} has the same thresholds as the approved version "
                f"{previous.version}: approving it would change nothing the device runs. "
                "Reject it, or leave it proposed."
            )
        return
    exo_model = session.get_one(SubjectRow, row.subject_id).exo_model
    if exo_model not in EXO_MODELS:
        return  # no Table I defaults (an "other" exoskeleton): nothing runs without a set
    if ThresholdSet.default(exo_model) == proposed:
        raise ConflictError(
            f"Version {row.version} has the Table I defaults the device runs when nothing is "
            "approved: approving it would change nothing. Reject it, or leave it proposed."
        )


def _check_signature(
    session: Session,
    row: ThresholdSetRow,
    user: UserRow,
    password: str,
    limits: SignatureLimits | None,
    *,
    action: str = REFUSED,
) -> None:
    """The signer's password, counted as a login (``limits``; None: in-process, no limit)."""

    def refused(**after: Any) -> None:  # the attempt is kept in the trail (keep_writes)
        audit.record(
            session,
            actor=audit.actor_of(user=user),
            action=action,
            entity_type="threshold_set",
            entity_id=row.id,
            after=after,
        )

    if limits is None:
        try:
            authz.require_signature(user, password)
        except ForbiddenError:
            refused(reason="wrong password")
            raise
        return
    try:  # the failure slot first (blocked: the password is not even checked)
        slot = auth.reserve_signature(session, user=user, **limits.kwargs())
    except auth.SignatureRefusedError as exc:
        if exc.session_ended:  # once per session; a refusal leaving it open is only counted
            refused(
                reason="too many wrong passwords",
                retry_after_s=exc.retry_after_s,
                scope=exc.scope,
                session_ended=True,
            )
        raise
    try:
        authz.require_signature(user, password)
    except ForbiddenError:
        try:
            failures = auth.signature_failed(session, slot=slot, user=user, **limits.kwargs())
        except auth.SignatureRefusedError as exc:
            refused(
                reason="wrong password",
                client=limits.client,
                scope=exc.scope,
                session_ended=exc.session_ended,
            )
            raise exc from None
        refused(reason="wrong password", client=limits.client, failures=failures)
        raise
    auth.signature_right(session, slot)


def _verdict_to_record(session: Session, row: ThresholdSetRow) -> dict[str, Any] | None:
    """The verdict of a set without one of this server's (set_verdicts), or None (has one)."""
    subject = session.get_one(SubjectRow, row.subject_id)
    base_row = _approved_now(session, subject.id)
    if not set_verdicts.needs_judging(row, base_row, subject):
        return None
    try:
        thresholds = ThresholdSet.from_dict(row.document)
    except ValueError as exc:
        raise InvalidInputError(f"Threshold set {row.id} cannot be approved: {exc}.") from None
    return set_verdicts.judge_set(
        session, subject=subject, thresholds=thresholds, base_row=base_row, at="approval"
    )


def _record_verdict(
    session: Session,
    row: ThresholdSetRow,
    judged: dict[str, Any] | None,
    previous: ThresholdSetRow | None,
    actor: str,
) -> None:
    """Store the verdict judged for this approval, if it still compares with what is in use."""
    if judged is None and "judged" not in row.metrics:
        return  # a tuning job's own verdict
    subject = session.get_one(SubjectRow, row.subject_id)
    against = (judged or row.metrics)["judged"].get("against")
    if against != set_verdicts.against(previous, subject):
        raise ConflictError(
            f"Threshold set {row.id} was judged against another approved set than the one in "
            "use now (someone approved a set meanwhile); approve it again to judge it anew."
        )
    if judged is None:
        return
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


def approve(
    session: Session,
    *,
    set_id: int,
    user: UserRow,
    password: str,
    meaning: str,
    if_match: int,
    approve_despite: Sequence[str] | None = None,
    limits: SignatureLimits | None = None,
    allow_self_approval: bool = False,
) -> ThresholdSetRow:
    """Approve a proposed set (signed by the user's password); supersede the approved one.

    ``If-Match`` and the status are checked before the password, so that only a set one may
    approve can be tried; a wrong password counts as a failed login (``limits``: the API's
    request; None only in-process). A set without a verdict of this server's is judged
    first (:mod:`.set_verdicts`). A set that is not offered (``metrics.offered`` false) is
    approved only when ``approve_despite`` names exactly what it is approved despite
    (:func:`despite`). Who proposed the set does not sign it unless ``allow_self_approval``.
    """
    row = get_set(session, set_id=set_id)
    actor = audit.actor_of(user=user)
    require_current(session, row, if_match)
    _require_proposed(row)
    if not allow_self_approval:
        _require_other_signer(session, row, user)
    _check_signature(session, row, user, password, limits)
    judged = _verdict_to_record(session, row)  # slow (every labelled trial): before the lock
    live = _live_regressions(session, row)  # slow too: the run's unseen trials
    row = _reload_locked(session, row)
    require_current(session, row, if_match)
    _require_proposed(row)
    previous = _approved_now(session, row.subject_id)
    _require_approvable(session, row, previous)
    _record_verdict(session, row, judged, previous, actor)
    confirmed = _confirmed(session, row, approve_despite, actor, live)
    before = snapshot(row)
    superseded = None
    if previous is not None:
        superseded = snapshot(previous)
        _change_status(session, previous, "approved", "superseded")  # the old one goes first
    if confirmed:
        meaning += "; approved despite: " + "; ".join(confirmed)
    _change_status(
        session,
        row,
        "proposed",
        "approved",
        newest_version=if_match,
        decided_by=user.id,
        decided_at=utcnow(),
        decision_meaning=meaning,
    )
    audit.record(
        session,
        actor=actor,
        action="threshold_set.approved",
        entity_type="threshold_set",
        entity_id=row.id,
        before=before | {"superseded": superseded},
        after=snapshot(row)
        | {
            "superseded_set_id": previous.id if previous else None,
            "despite": confirmed,
            "live_regressions": list(live),
        },
    )
    # A signed set ends the subject's personalization runs: their candidates were proposed
    # against the set that was approved before (docs/personalization.md).
    personalization_end.end_runs(
        session, reason="approved", actor=actor, subject_id=row.subject_id, user_id=user.id
    )
    # ... and its exploration grants: each was signed to run beside the set approved then.
    exploration_end.on_approved_set_changed(session, subject_id=row.subject_id, actor=actor)
    return row


def _live_regressions(session: Session, row: ThresholdSetRow) -> list[str]:
    """The live verdict's regressions when the set is a personalization run's candidate."""
    verdict = live_proof.live_verdict(session, set_row=row)
    return [] if verdict is None else list(verdict.regressions)


def _confirmed(
    session: Session,
    row: ThresholdSetRow,
    acknowledged: Sequence[str] | None,
    actor: str,
    live: Sequence[str] = (),
) -> list[str]:
    """:func:`despite`, with a refused acknowledgement kept in the trail as an attempt."""
    try:
        return despite(row, acknowledged, live)
    except NotAcknowledgedError as exc:  # nothing else is written before this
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


def despite(
    row: ThresholdSetRow, acknowledged: Sequence[str] | None, live: Sequence[str] = ()
) -> list[str]:
    """What approving ``row`` is despite: [] for a set offered as is, or one without a verdict.

    A set that is not offered (its tuning job's proof found it worse, or no better, on
    trials it did not train on) is approved only when ``acknowledged`` names every phrase of
    its ``metrics.approve_despite``, no more and no fewer (in any order); a stale or partial
    acknowledgement is refused, and so is one for a set with nothing to acknowledge. ``live``
    are the regressions of a personalization run's live verdict on the set (services/
    live_proof.py): each must be acknowledged too, as ``LIVE_PREFIX`` + the phrase, offered
    by its job or not.
    """
    offered = row.metrics.get("offered")
    why = str(row.metrics.get("reason") or "Not offered.").removeprefix(NOT_OFFERED)
    required = [LIVE_PREFIX + p for p in live]
    if offered is False:
        required = [str(p) for p in row.metrics.get("approve_despite") or [why.rstrip(".")]]
        required += [LIVE_PREFIX + p for p in live]
    given = list(acknowledged or [])
    if not required:  # offered, or no verdict (manual, imported, older jobs), none live
        if given:
            raise ConflictError(
                f"Threshold set {row.id} is not one to approve despite anything: "
                + (_offered_by(row) if offered else "it has no verdict. ")
                + "Approve it without approve_despite."
            )
        return []
    if sorted(given) == sorted(required):
        return required
    each = (
        "each regression"
        if row.metrics.get("regressions") or live
        else "that you approve it despite"
    )
    stale = "The acknowledgement does not name this set's regressions exactly. " if given else ""
    reason = (
        f"This set is not offered for approval: {why}"
        if offered is False
        else "On the live trials it did not train on, this set is worse than the approved one."
    )
    raise NotAcknowledgedError(
        f"{stale}{reason} To approve it anyway, confirm {each}: " + "; ".join(required) + ".",
        missing=[p for p in required if p not in given],
        extra=[p for p in given if p not in required],
    )


def _offered_by(row: ThresholdSetRow) -> str:
    if "judged" in row.metrics or row.tuning_job_id is None:
        return "its verdict offers it as it is. "
    return "its tuning job offered it as it is. "


def reject(session: Session, *, set_id: int, user: UserRow, reason: str) -> ThresholdSetRow:
    """Reject a proposed set, with the reason (one atomic state change, as an approval).

    Its pending or in-force exploration grant is revoked in the same transaction.
    """
    row = get_set(session, set_id=set_id)
    _require_proposed(row, "rejected")
    row = _reload_locked(session, row)
    _require_proposed(row, "rejected")
    before = snapshot(row)
    _change_status(
        session,
        row,
        "proposed",
        "rejected",
        decided_by=user.id,
        decided_at=utcnow(),
        decision_meaning=reason,
    )
    actor = audit.actor_of(user=user)
    audit.record(
        session,
        actor=actor,
        action="threshold_set.rejected",
        entity_type="threshold_set",
        entity_id=row.id,
        before=before,
        after=snapshot(row),
    )
    # A rejected set runs on no device: its exploration grant ends now, in force or not.
    exploration_end.on_set_rejected(session, set_id=row.id, actor=actor)
    return row


def check_signer(
    session: Session,
    row: ThresholdSetRow,
    *,
    user: UserRow,
    password: str,
    if_match: int,
    limits: SignatureLimits | None,
    allow_self_approval: bool,
    refused: str,
) -> None:
    """The checks an approval makes of its signer, for another signed act on a proposed set.

    The same order and rules as :func:`approve` (an exploration grant uses it): ``If-Match``
    is the subject's current version (412), the set is proposed (409), its proposer does not
    sign it (403, four eyes), and the password is right, counted as a login (403, 429).
    A refusal is audited as ``refused``.
    """
    require_current(session, row, if_match)
    _require_proposed(row, "signed for an exploration trial")
    if not allow_self_approval:
        _require_other_signer(session, row, user, refused=refused)
    _check_signature(session, row, user, password, limits, action=refused)
