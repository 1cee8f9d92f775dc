"""``/sessions``: visits of a subject; list and end them, start or import trials in them."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, File, Form, Query, Response, UploadFile, status
from sqlalchemy.orm import Session

from ..db.engine import after_commit
from ..deps import CurrentUser, SessionDep, TwinHubDep
from ..schemas.trial_import import TrialImportOut
from ..schemas.trials import SessionCreate, SessionListItem, SessionOut, TrialBrief, TrialOut
from ..services import sessions, trial_import, twin
from ..services.audit import actor_of
from . import PathInt, documented

router = APIRouter(prefix="/sessions", tags=["sessions and trials"])

_404 = documented(status_404="No such session.")
_ENDED = documented(status_409="The session has ended.")


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses=documented(
        status_403="A device is given and the caller is not a clinician.",
        status_404="No such subject or device.",
    ),
)
def create_session(
    body: SessionCreate,
    session: SessionDep,
    user: CurrentUser,
    hub: TwinHubDep,
) -> SessionOut:
    """Open a session of a subject, optionally with the device that streams its trials.

    With a device, only a clinician may: the device then runs this subject's approved
    thresholds (its Table I defaults when it has none).
    """
    visit = sessions.create_session(
        session, session_in=body, user_id=user.id, actor=actor_of(user=user)
    )
    after_commit(session, hub.notify, twin.device_of_session(session, session_id=visit.id))
    return SessionOut.model_validate(visit)


@router.get("", responses=documented(status_404="No such subject or device."))
def list_sessions(
    session: SessionDep,
    _user: CurrentUser,
    subject_id: Annotated[int | None, Query(description="Only this subject's sessions.")] = None,
    device_id: Annotated[int | None, Query(description="Only this device's sessions.")] = None,
    open_: Annotated[
        bool | None,
        Query(alias="open", description="true: only sessions not ended; false: only ended."),
    ] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> list[SessionListItem]:
    """List sessions newest first (all, or of a subject or device, open or ended), with counts."""
    found = sessions.list_sessions(
        session,
        subject_id=subject_id,
        device_id=device_id,
        is_open=open_,
        limit=limit,
        offset=offset,
    )
    return [SessionListItem.model_validate(x) for x in found]


def _with_trials(session: Session, session_id: int) -> SessionOut:
    visit = sessions.get_session(session, session_id=session_id)
    trials = sessions.list_trials(session, session_id=visit.id)
    out = SessionOut.model_validate(visit)
    out.trials = [TrialBrief.model_validate(t) for t in trials]
    return out


@router.get("/{session_id}", responses=_404)
def get_session(session_id: int, session: SessionDep, _user: CurrentUser) -> SessionOut:
    """Show a session and its trials."""
    return _with_trials(session, session_id)


@router.post(
    "/{session_id}/end",
    responses=_404 | documented(status_409="The session has ended, or a trial is recording."),
)
def end_session(
    session_id: int,
    session: SessionDep,
    user: CurrentUser,
    hub: TwinHubDep,
) -> SessionOut:
    """End a session (no trial may be recording); it then takes no new trials."""
    sessions.end_session(session, session_id=session_id, actor=actor_of(user=user))
    after_commit(session, hub.notify, twin.device_of_session(session, session_id=session_id))
    return _with_trials(session, session_id)


@router.post("/{session_id}/trials", status_code=status.HTTP_201_CREATED, responses=_404 | _ENDED)
def start_trial(
    session_id: int,
    session: SessionDep,
    user: CurrentUser,
    hub: TwinHubDep,
) -> TrialOut:
    """Start the next trial of a session (status recording)."""
    trial = sessions.start_trial(session, session_id=session_id, actor=actor_of(user=user))
    after_commit(session, hub.notify, twin.device_of_session(session, session_id=session_id))
    return TrialOut.model_validate(sessions.trial_summary(session, trial_id=trial.id))


@router.post(
    "/{session_id}/trials/import",
    status_code=status.HTTP_201_CREATED,
    responses=_404
    | _ENDED
    | {200: {"model": TrialImportOut, "description": "A dry run: what would be imported."}}
    | documented(
        status_422="A file has problems (nothing stored), of another subject, or a bad mapping."
    ),
)
def import_trial(
    session_id: PathInt,
    file: Annotated[
        list[UploadFile],
        File(description="Trial files: exotune CSV or Parquet, or recordings read with a mapping."),
    ],
    response: Response,
    session: SessionDep,
    user: CurrentUser,
    mapping: Annotated[
        str | None, Form(description="A column mapping, TOML or JSON text (docs/import.md).")
    ] = None,
    preset: Annotated[
        str | None, Form(description="A mapping preset, e.g. exomove; extended by mapping.")
    ] = None,
    leg: Annotated[
        Literal["left", "right", "unknown"] | None,
        Form(description="The leg to import; unknown: a side not known, imported as the right."),
    ] = None,
    dry_run: Annotated[bool, Form(description="Only report; store nothing.")] = False,
) -> TrialImportOut:
    """Import trial files, all or none: their samples, and their ground-truth modes as labels."""
    outcome = trial_import.import_files(
        session,
        session_id=session_id,
        files=[trial_import.UploadedFile(f.filename or "upload.csv", f.file.read()) for f in file],
        mapping=trial_import.resolve_mapping(mapping_text=mapping, preset=preset),
        leg=leg,
        dry_run=dry_run,
        user_id=user.id,
        actor=actor_of(user=user),
    )
    if outcome.dry_run:
        response.status_code = status.HTTP_200_OK
    summaries = [sessions.trial_summary(session, trial_id=t.id) for t in outcome.trials]
    return TrialImportOut.build(
        outcome.report,
        summaries,
        dry_run=outcome.dry_run,
        digests=outcome.digests,
        trial_ids=outcome.trial_ids,
    )
