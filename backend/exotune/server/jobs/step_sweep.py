"""The sweep that steps personalization runs: a due step's job is made, committed, submitted.

Run every second by the app (and right after a trial's labels are marked done). Each run is
looked at in its own transaction, so one run's trouble does not hold back the others; a
step another server process made first (the unique run and number) is skipped quietly.
"""

from __future__ import annotations

import logging
from typing import Any

from sqlalchemy.exc import IntegrityError, SQLAlchemyError

from ..db.engine import transaction
from ..errors import AppError
from ..services.personalization_steps import active_run_ids, step_if_due
from .queue import JobQueue

log = logging.getLogger(__name__)


def sweep_runs(sessions: Any, queue: JobQueue) -> list[int]:
    """Make every due step of the active runs and submit its job; return the jobs' ids."""
    try:
        with transaction(sessions) as session:
            run_ids = active_run_ids(session)
    except SQLAlchemyError:  # no database or no schema yet: /readyz reports it
        log.warning("personalization sweep skipped: the database is not ready", exc_info=True)
        return []
    submitted = []
    for run_id in run_ids:
        try:
            with transaction(sessions) as session:
                job = step_if_due(session, run_id=run_id)
                job_id = job.id if job is not None else None
        except IntegrityError:  # another process made this step first
            continue
        except (SQLAlchemyError, AppError):
            log.warning("personalization run %s: no step made", run_id, exc_info=True)
            continue
        if job_id is not None:
            queue.submit(job_id)  # after the commit: a worker always finds the row
            submitted.append(job_id)
    return submitted
