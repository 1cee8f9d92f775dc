"""Exploration trials: sign a proposed set for a session's next trial only; revoke; list."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, Query, Request, status

from ..db.engine import after_commit
from ..deps import (
    CurrentUser,
    RequireClinician,
    RequireClinicianAuth,
    SessionDep,
    SettingsDep,
    SigningKeyDep,
    TwinHubDep,
    client_address,
)
from ..schemas.exploration import ExploreIn, GrantOut
from ..services import approvals, exploration, exploration_views, twin
from . import documented

router = APIRouter(tags=["exploration trials"])

_404 = documented(status_404="No such threshold set, session or grant.")


@router.post(
    "/threshold-sets/{set_id}/explore",
    status_code=status.HTTP_201_CREATED,
    responses=_404
    | documented(
        status_403=(
            "Exploration trials are off (EXOTUNE_EXPLORATION_TRIALS), the signer proposed the "
            "set (four eyes), or a wrong password (audited, counts as a failed login)."
        ),
        status_409=(
            "The set is not proposed or not of the session's subject; the session ended, has "
            "no device, has a recording trial or a pending grant."
        ),
        status_412="If-Match is not the subject's current version.",
        status_422="The set lies outside Ω, or bad values (max_duration_s 10–900).",
        status_428="If-Match is missing.",
        status_429="Too many wrong passwords (signatures and logins).",
    ),
)
def explore_threshold_set(
    set_id: int,
    body: ExploreIn,
    request: Request,
    session: SessionDep,
    current: RequireClinicianAuth,
    settings: SettingsDep,
    key: SigningKeyDep,
    if_match: Annotated[
        str | None, Header(description="The subject's current threshold-set version (ETag).")
    ] = None,
) -> GrantOut:
    """Sign a proposed set for the session's next trial only (an exploration trial)."""
    exploration.require_enabled(settings)  # before anything else, the password included
    found = exploration.grant(
        session,
        set_id=set_id,
        session_id=body.session_id,
        user=current.user,
        password=body.password,
        if_match=approvals.parse_if_match(if_match),
        max_duration_s=body.max_duration_s,
        settings=settings,
        limits=approvals.SignatureLimits(current.token, client_address(request), settings),
    )
    return GrantOut.model_validate(exploration_views.grant_view(session, found, key=key))


@router.post(
    "/exploration-grants/{grant_id}/revoke",
    responses=_404 | documented(status_409="The grant has ended already."),
)
def revoke_grant(
    grant_id: int,
    session: SessionDep,
    user: RequireClinician,
    key: SigningKeyDep,
    hub: TwinHubDep,
) -> GrantOut:
    """End a pending or in-force grant: the device reverts to the approved set."""
    found = exploration.revoke(session, grant_id=grant_id, user=user)
    after_commit(session, hub.notify, twin.device_of_session(session, session_id=found.session_id))
    return GrantOut.model_validate(exploration_views.grant_view(session, found, key=key))


@router.get("/exploration-grants/{grant_id}", responses=_404)
def get_grant(
    grant_id: int, session: SessionDep, _user: CurrentUser, key: SigningKeyDep
) -> GrantOut:
    """One grant, with its trial's chunks by the set the device reported in force."""
    found = exploration.get_grant(session, grant_id=grant_id)
    return GrantOut.model_validate(exploration_views.grant_view(session, found, key=key))


@router.get("/sessions/{session_id}/exploration-grants", responses=_404)
def list_grants(
    session_id: int,
    session: SessionDep,
    _user: CurrentUser,
    key: SigningKeyDep,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> list[GrantOut]:
    """A session's grants, newest first."""
    found = exploration_views.grants_of_session(
        session, session_id=session_id, limit=limit, offset=offset
    )
    return [
        GrantOut.model_validate(exploration_views.grant_view(session, grant, key=key))
        for grant in found
    ]
