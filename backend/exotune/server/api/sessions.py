"""``/sessions``: visits of a subject; start trials in them or import recorded trial files."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, File, UploadFile, status

from ..deps import CurrentUser, SessionDep
from ..schemas.trials import SessionCreate, SessionOut, TrialBrief, TrialOut
from ..services import sessions, trial_import
from ..services.audit import actor_of
from . import documented

router = APIRouter(prefix="/sessions", tags=["sessions and trials"])

_404 = documented(status_404="No such session.")


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses=documented(status_404="No such subject or device."),
)
def create_session(body: SessionCreate, session: SessionDep, user: CurrentUser) -> SessionOut:
    """Open a session of a subject, optionally with the device that streams its trials."""
    visit = sessions.create_session(
        session, session_in=body, user_id=user.id, actor=actor_of(user=user)
    )
    return SessionOut.model_validate(visit)


@router.get("/{session_id}", responses=_404)
def get_session(session_id: int, session: SessionDep, _user: CurrentUser) -> SessionOut:
    """Show a session and its trials."""
    visit = sessions.get_session(session, session_id=session_id)
    trials = sessions.list_trials(session, session_id=visit.id)
    out = SessionOut.model_validate(visit)
    out.trials = [TrialBrief.model_validate(t) for t in trials]
    return out


@router.post("/{session_id}/trials", status_code=status.HTTP_201_CREATED, responses=_404)
def start_trial(session_id: int, session: SessionDep, user: CurrentUser) -> TrialOut:
    """Start the next trial of a session (status recording)."""
    trial = sessions.start_trial(session, session_id=session_id, actor=actor_of(user=user))
    return TrialOut.model_validate(sessions.trial_summary(session, trial_id=trial.id))


@router.post(
    "/{session_id}/trials/import",
    status_code=status.HTTP_201_CREATED,
    responses=_404 | documented(status_422="Not a valid trial file, or of another subject."),
)
def import_trial(
    session_id: int,
    file: Annotated[UploadFile, File(description="An exotune trial CSV file.")],
    session: SessionDep,
    user: CurrentUser,
) -> TrialOut:
    """Import a trial CSV file: its samples, and its ground-truth modes as labels."""
    trial = trial_import.import_trial(
        session,
        session_id=session_id,
        data=file.file.read(),
        filename=file.filename or "upload.csv",
        user_id=user.id,
        actor=actor_of(user=user),
    )
    return TrialOut.model_validate(sessions.trial_summary(session, trial_id=trial.id))
