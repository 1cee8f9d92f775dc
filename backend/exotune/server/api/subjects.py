"""``/subjects``: pseudonymous subjects; clinicians create and change them, everyone reads."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, status

from ..db.engine import after_commit
from ..deps import CurrentUser, RequireClinician, SessionDep, TwinHubDep
from ..schemas.subjects import SubjectCreate, SubjectOut, SubjectTrialOut, SubjectUpdate
from ..services import subjects, twin
from ..services.audit import actor_of
from . import MAX_PAGE, PageLimit, PageOffset, documented

router = APIRouter(prefix="/subjects", tags=["subjects"])

_404 = documented(status_404="No such subject.")
_409 = documented(status_409="The code is taken by another subject.")


@router.post("", status_code=status.HTTP_201_CREATED, responses=_409)
def create_subject(body: SubjectCreate, session: SessionDep, user: RequireClinician) -> SubjectOut:
    """Create a subject."""
    subject = subjects.create_subject(session, subject_in=body, actor=actor_of(user=user))
    return SubjectOut.model_validate(subjects.subject_view(session, subject=subject))


@router.get("")
def list_subjects(
    session: SessionDep,
    _user: CurrentUser,
    q: Annotated[str | None, Query(max_length=64, description="Part of the code.")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
    accuracy: Annotated[
        bool,
        Query(
            description="Also each subject's `accuracy` (replays every labelled trial not "
            "replayed since it changed; null without this)."
        ),
    ] = False,
) -> list[SubjectOut]:
    """List subjects by code (optionally those whose code contains ``q``), with summaries."""
    found = subjects.list_subjects(session, q=q, limit=limit, offset=offset)
    views = subjects.views(session, found, accuracy=accuracy)
    return [SubjectOut.model_validate(s) for s in views]


@router.get("/{subject_id}", responses=_404)
def get_subject(
    subject_id: int,
    session: SessionDep,
    _user: CurrentUser,
    accuracy: Annotated[
        bool,
        Query(
            description="Also the subject's `accuracy` (replays its labelled trials not replayed "
            "since they changed; null without this)."
        ),
    ] = False,
) -> SubjectOut:
    """Show one subject with its summary."""
    subject = subjects.get_subject(session, subject_id=subject_id)
    view = subjects.subject_view(session, subject=subject, accuracy=accuracy)
    return SubjectOut.model_validate(view)


@router.get("/{subject_id}/trials", responses=_404)
def list_subject_trials(
    subject_id: int,
    session: SessionDep,
    _user: CurrentUser,
    limit: PageLimit = MAX_PAGE,
    offset: PageOffset = 0,
) -> list[SubjectTrialOut]:
    """List every trial of a subject, oldest first, with sample and label counts."""
    found = subjects.list_trials(session, subject_id=subject_id, limit=limit, offset=offset)
    return [SubjectTrialOut.model_validate(t) for t in found]


@router.patch("/{subject_id}", responses=_404 | _409)
def update_subject(
    subject_id: int,
    body: SubjectUpdate,
    session: SessionDep,
    user: RequireClinician,
    hub: TwinHubDep,
) -> SubjectOut:
    """Change the fields sent of one subject."""
    subject = subjects.update_subject(
        session, subject_id=subject_id, changes=body, actor=actor_of(user=user)
    )
    # The signed document names the subject's code: its devices get it re-issued.
    after_commit(session, hub.notify, twin.devices_following(session, subject_id=subject.id))
    return SubjectOut.model_validate(subjects.subject_view(session, subject=subject))
