"""Personalization runs: start one on a session, follow it, stop it; mark a trial's labels done.

Steps are made by the app's sweep (jobs/step_sweep.py) after the commit; starting a run and
marking labels done wake it, so a step due now does not wait for the next second.
"""

from __future__ import annotations

import asyncio
from typing import Annotated

from fastapi import APIRouter, BackgroundTasks, Query, Request, status

from ..deps import CurrentUser, RequireClinician, SessionDep
from ..schemas.personalization import RunCreate, RunOut
from ..schemas.trials import TrialOut
from ..services import personalization, sessions
from ..services.personalization_views import run_view
from . import PathInt, documented

router = APIRouter(tags=["personalization runs"])

_RUN_404 = documented(status_404="No such personalization run.")


async def _wake(request: Request) -> None:
    """Run the personalization sweep now (a background task: after the commit)."""
    wake: asyncio.Event = request.app.state.step_wake
    wake.set()


@router.post(
    "/sessions/{session_id}/personalization-runs",
    status_code=status.HTTP_201_CREATED,
    responses=documented(
        status_404="No such session.",
        status_409="The session has ended or has an active run.",
        status_422="Unknown method or pair; a budget or interval out of range.",
    ),
)
def start_run(
    session_id: PathInt,
    body: RunCreate,
    request: Request,
    background: BackgroundTasks,
    session: SessionDep,
    user: RequireClinician,
) -> RunOut:
    """Start a personalization run on an open session: a tuning step per completed trial."""
    run = personalization.start_run(session, session_id=session_id, run_in=body, user=user)
    background.add_task(_wake, request)
    return RunOut.model_validate(run_view(session, run))


@router.get(
    "/sessions/{session_id}/personalization-runs",
    responses=documented(status_404="No such session."),
)
def list_runs(
    session_id: PathInt,
    session: SessionDep,
    _user: CurrentUser,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> list[RunOut]:
    """List a session's personalization runs, newest first."""
    runs = personalization.list_runs(session, session_id=session_id, limit=limit, offset=offset)
    return [RunOut.model_validate(run_view(session, run)) for run in runs]


@router.get("/personalization-runs/{run_id}", responses=_RUN_404)
def get_run(run_id: PathInt, session: SessionDep, _user: CurrentUser) -> RunOut:
    """Show a run: its steps, candidate, evaluations so far and what it waits for."""
    run = personalization.get_run(session, run_id=run_id)
    return RunOut.model_validate(run_view(session, run))


@router.post(
    "/personalization-runs/{run_id}/stop",
    responses=_RUN_404 | documented(status_409="The run has ended."),
)
def stop_run(run_id: PathInt, session: SessionDep, user: RequireClinician) -> RunOut:
    """Stop an active run (its queued or running step job is cancelled)."""
    run = personalization.stop_run(session, run_id=run_id, user=user)
    return RunOut.model_validate(run_view(session, run))


@router.post(
    "/trials/{trial_id}/labels-done",
    tags=["sessions and trials"],
    responses=documented(status_404="No such trial.", status_409="The trial is recording."),
)
def labels_done(
    trial_id: PathInt,
    request: Request,
    background: BackgroundTasks,
    session: SessionDep,
    user: CurrentUser,
) -> TrialOut:
    """Mark a stopped trial's labels complete: a personalization run steps on it now."""
    personalization.labels_done(session, trial_id=trial_id, user=user)
    background.add_task(_wake, request)
    return TrialOut.model_validate(sessions.trial_summary(session, trial_id=trial_id))
