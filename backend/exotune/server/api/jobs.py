"""Tuning jobs: start one for a subject, follow it (JSON or server-sent events), cancel it.

Submit after commit: the route hands the job id to the queue as a background task,
which Starlette runs after the response; the session dependency (``scope="function"``)
has committed the job row before the response is sent, so a worker always finds it.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, BackgroundTasks, Query, Request, status
from fastapi.responses import StreamingResponse
from starlette.concurrency import run_in_threadpool

from ..db.engine import transaction
from ..deps import CurrentUser, RequireClinician, SessionDep
from ..jobs.queue import JobQueue
from ..schemas.jobs import TuningJobCreate, TuningJobOut
from ..services import jobs
from . import documented

router = APIRouter(tags=["tuning jobs"])

_404 = documented(status_404="No such subject or job.")
POLL_S = 0.5


@router.post(
    "/subjects/{subject_id}/tuning-jobs",
    status_code=status.HTTP_202_ACCEPTED,
    responses=_404 | documented(status_422="Unknown method or pair; no or foreign trials."),
)
def create_tuning_job(
    subject_id: int,
    body: TuningJobCreate,
    request: Request,
    background: BackgroundTasks,
    session: SessionDep,
    user: RequireClinician,
) -> TuningJobOut:
    """Queue a tuning job for the subject (202: follow it at /tuning-jobs/{id})."""
    job = jobs.create_job(session, subject_id=subject_id, job_in=body, user=user)
    queue: JobQueue = request.app.state.job_queue
    background.add_task(queue.submit, job.id)  # runs after the commit and the response
    return TuningJobOut.model_validate(jobs.job_view(session, job_id=job.id))


@router.get(
    "/subjects/{subject_id}/tuning-jobs", responses=documented(status_404="No such subject.")
)
def list_tuning_jobs(
    subject_id: int,
    session: SessionDep,
    _user: CurrentUser,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> list[TuningJobOut]:
    """List a subject's jobs newest first (``trace`` is left empty: GET the job for it)."""
    found = jobs.list_jobs(session, subject_id=subject_id, limit=limit, offset=offset)
    return [TuningJobOut.model_validate(j) for j in found]


@router.get(
    "/tuning-jobs",
    responses=documented(status_404="No such subject.", status_422="Unknown method or status."),
)
def list_all_tuning_jobs(
    session: SessionDep,
    _user: CurrentUser,
    subject_id: Annotated[int | None, Query(description="Only this subject's jobs.")] = None,
    method: Annotated[str | None, Query(description="Only jobs of this method.")] = None,
    status: Annotated[str | None, Query(description="Only jobs in this status.")] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> list[TuningJobOut]:
    """List every subject's jobs newest first, to compare runs across subjects (no trace)."""
    found = jobs.list_jobs(
        session, subject_id=subject_id, method=method, status=status, limit=limit, offset=offset
    )
    return [TuningJobOut.model_validate(j) for j in found]


@router.get("/tuning-jobs/{job_id}", responses=_404)
def get_tuning_job(job_id: int, session: SessionDep, _user: CurrentUser) -> TuningJobOut:
    """Show a job: status, progress, trace so far, result, error and whether it is stale."""
    return TuningJobOut.model_validate(jobs.job_view(session, job_id=job_id))


@router.post(
    "/tuning-jobs/{job_id}/cancel",
    responses=_404 | documented(status_409="The job has finished."),
)
def cancel_tuning_job(job_id: int, session: SessionDep, user: RequireClinician) -> TuningJobOut:
    """Cancel a queued job, or ask a running one to stop."""
    job = jobs.cancel_job(session, job_id=job_id, user=user)
    return TuningJobOut.model_validate(jobs.job_view(session, job_id=job.id))


@router.get(
    "/tuning-jobs/{job_id}/events",
    response_class=StreamingResponse,
    responses=_404 | {200: {"content": {"text/event-stream": {}}}},
)
def tuning_job_events(
    job_id: int, request: Request, session: SessionDep, _user: CurrentUser
) -> StreamingResponse:
    """Stream server-sent events: ``progress`` on every change, then ``done``."""
    jobs.get_job(session, job_id=job_id)  # 404 before the stream starts
    factory = request.app.state.sessions

    def poll() -> tuple[str, dict[str, object]]:
        with transaction(factory) as s:
            job = jobs.get_job(s, job_id=job_id)
            return job.status, dict(job.progress)

    async def stream() -> AsyncIterator[str]:
        last: tuple[str, dict[str, object]] | None = None
        while True:
            current = await run_in_threadpool(poll)
            if current != last:
                data = {"status": current[0], "progress": current[1]}
                yield f"event: progress\ndata: {json.dumps(data)}\n\n"
                last = current
            if current[0] in jobs.FINISHED:
                yield f"event: done\ndata: {json.dumps({'status': current[0]})}\n\n"
                return
            if await request.is_disconnected():
                return
            await asyncio.sleep(POLL_S)

    return StreamingResponse(stream(), media_type="text/event-stream")
