"""Threshold sets: list a subject's versions, propose manually, approve (signed) or reject."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Request, Response, status

from ..db.engine import after_commit
from ..deps import (
    CurrentUser,
    RequireClinician,
    RequireClinicianAuth,
    SessionDep,
    SettingsDep,
    TwinHubDep,
    client_address,
)
from ..schemas.threshold_sets import ApprovalIn, RejectionIn, ThresholdSetCreate, ThresholdSetOut
from ..services import approvals, threshold_sets, twin
from . import MAX_PAGE, PageLimit, PageOffset, documented

router = APIRouter(tags=["threshold sets"])

_404 = documented(status_404="No such subject or threshold set.")


def _etag(version: int) -> str:
    return f'"{version}"'


@router.get("/subjects/{subject_id}/threshold-sets", responses=_404)
def list_threshold_sets(
    subject_id: int,
    response: Response,
    session: SessionDep,
    _user: CurrentUser,
    limit: PageLimit = MAX_PAGE,
    offset: PageOffset = 0,
) -> list[ThresholdSetOut]:
    """List the subject's threshold sets, newest first; the ETag is the current version."""
    rows = threshold_sets.list_sets(session, subject_id=subject_id, limit=limit, offset=offset)
    response.headers["ETag"] = _etag(threshold_sets.current_version(session, subject_id=subject_id))
    return [
        ThresholdSetOut.model_validate(view) for view in threshold_sets.set_views(session, rows)
    ]


@router.post(
    "/subjects/{subject_id}/threshold-sets",
    status_code=status.HTTP_201_CREATED,
    responses=_404 | documented(status_422="A threshold outside Ω, or an invalid document."),
)
def propose_threshold_set(
    subject_id: int,
    body: ThresholdSetCreate,
    response: Response,
    session: SessionDep,
    user: RequireClinician,
) -> ThresholdSetOut:
    """Propose a manual threshold set (the subject's next version)."""
    row = threshold_sets.propose_manual(
        session, subject_id=subject_id, document=body.model_dump(exclude_none=True), user=user
    )
    response.headers["ETag"] = _etag(row.version)
    return ThresholdSetOut.model_validate(threshold_sets.set_view(session, row))


@router.post(
    "/threshold-sets/{set_id}/approve",
    responses=_404
    | documented(
        status_403="Wrong password (the attempt is audited and counts as a failed login).",
        status_429=(
            "Too many wrong passwords (signatures and logins): the session is ended and the "
            "account's logins are blocked for Retry-After seconds."
        ),
        status_409=(
            "The set is not proposed, a newer version is approved, or the set is not offered "
            "for approval and approve_despite does not name exactly what it is approved despite."
        ),
        status_412="If-Match is not the subject's current version.",
        status_428="If-Match is missing.",
    ),
)
def approve_threshold_set(
    set_id: int,
    body: ApprovalIn,
    request: Request,
    session: SessionDep,
    current: RequireClinicianAuth,
    settings: SettingsDep,
    hub: TwinHubDep,
    if_match: Annotated[
        str | None, Header(description="The subject's current threshold-set version (ETag).")
    ] = None,
) -> ThresholdSetOut:
    """Approve a proposed set, signed with the password (one not offered: with approve_despite)."""
    version = approvals.parse_if_match(if_match)
    row = approvals.approve(
        session,
        set_id=set_id,
        user=current.user,
        password=body.password,
        meaning=body.meaning,
        if_match=version,
        approve_despite=body.approve_despite,
        limits=approvals.SignatureLimits(current.token, client_address(request), settings),
        allow_self_approval=settings.allow_self_approval,
    )
    # Devices in a session of this subject get the new document: wake them after the commit.
    after_commit(session, hub.notify, twin.devices_following(session, subject_id=row.subject_id))
    return ThresholdSetOut.model_validate(threshold_sets.set_view(session, row))


@router.post(
    "/threshold-sets/{set_id}/reject",
    responses=_404 | documented(status_409="The set is not proposed."),
)
def reject_threshold_set(
    set_id: int,
    body: RejectionIn,
    session: SessionDep,
    user: RequireClinician,
    hub: TwinHubDep,
) -> ThresholdSetOut:
    """Reject a proposed set, with the reason; its exploration grant ends (the device reverts)."""
    row = approvals.reject(session, set_id=set_id, user=user, reason=body.reason)
    # A device exploring it (a session of this subject) loses it: wake it after the commit.
    after_commit(session, hub.notify, twin.devices_following(session, subject_id=row.subject_id))
    return ThresholdSetOut.model_validate(threshold_sets.set_view(session, row))
