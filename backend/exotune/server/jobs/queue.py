"""The job queue: a Protocol, and the local pool of the embedded default.

A queue gets only a job id; the job function :func:`~.runner.run_job` reloads
everything from the database, so any queue (the local pool here, a Celery worker
later) runs the same code and leaves the same rows behind.
"""

from __future__ import annotations

import logging
import multiprocessing
import threading
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Protocol

from ..db.engine import make_engine, session_factory, transaction
from ..observability import configure_logging
from ..settings import Settings
from .runner import StopFlag, fail_if_running, run_job

log = logging.getLogger(__name__)
WORKER_DIED = (
    "the worker process running this job stopped unexpectedly (killed or out of memory); "
    "start the job again"
)

# The stop flag of a worker process, inherited from the queue at the process's start.
_worker_stop: StopFlag | None = None


class JobQueue(Protocol):
    """Where committed jobs go to be run."""

    def submit(self, job_id: int) -> None:
        """Run the job with this id (its row is committed already)."""

    def shutdown(self) -> None:
        """Stop taking jobs; ask running ones to stop and wait for them.

        A job stopped this way goes back to ``queued`` and resumes at the next start.
        """

    def check(self) -> str | None:
        """Why jobs cannot be sent now (a sentence for /readyz), or None."""

    def resend_unsent(self) -> None:
        """Send again the jobs that could not be sent (a broker outage); called periodically."""


def _init_worker(stop: StopFlag) -> None:
    global _worker_stop
    _worker_stop = stop


def _run_in_worker(settings: Settings, job_id: int) -> None:
    configure_logging(settings.log_format)  # a spawned process starts with no logging set up
    run_job(settings, job_id, _worker_stop)


class LocalJobQueue:
    """Jobs in a pool of the server process: ``settings.job_workers`` at once.

    ``settings.job_pool == "process"`` (the default) runs each job in a worker
    process (started with ``spawn``, so it shares no threads, locks or database
    connections with the server): the numeric work then never competes with the
    API for the interpreter lock. ``"thread"`` runs jobs in threads of the server
    process (less memory, no process start-up; tuning then slows the API down).
    Either way the job opens its own database engine and limits BLAS to one thread.
    """

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.futures: dict[int, Future[None]] = {}
        self._lock = threading.Lock()
        self._closed = False
        if settings.job_pool == "process":
            context = multiprocessing.get_context("spawn")
            self.stopping: StopFlag = context.Event()
        else:
            self.stopping = threading.Event()
        self._pool = self._new_pool()

    def _new_pool(self) -> Executor:
        workers = self.settings.job_workers
        if self.settings.job_pool == "thread":
            return ThreadPoolExecutor(workers, thread_name_prefix="exotune-job")
        return ProcessPoolExecutor(
            workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_init_worker,
            initargs=(self.stopping,),
        )

    def _call(self, job_id: int) -> tuple[Callable[..., None], tuple[Any, ...]]:
        if self.settings.job_pool == "thread":
            return run_job, (self.settings, job_id, self.stopping)
        return _run_in_worker, (self.settings, job_id)

    def submit(self, job_id: int) -> None:
        """Run the job in the pool (a pool broken by a dead worker is replaced first)."""
        with self._lock:
            if self._closed:
                return  # shutting down: the job stays queued and runs at the next start
            function, args = self._call(job_id)
            try:
                future = self._pool.submit(function, *args)
            except BrokenProcessPool:
                self._pool = self._new_pool()
                future = self._pool.submit(function, *args)
            self.futures[job_id] = future
        future.add_done_callback(lambda done: self._finished(job_id, done))

    def _finished(self, job_id: int, future: Future[None]) -> None:
        if future.cancelled():
            return  # cancelled by shutdown before it started: still queued in the database
        error = future.exception()
        if error is None:
            return
        if isinstance(error, BrokenProcessPool):
            # The job that was running is failed; jobs that had not started yet are
            # still queued in the database and go to a new pool.
            log.error("a job worker process died (tuning job %s was in the pool)", job_id)
            if self._fail(job_id, WORKER_DIED) == "queued":
                self.submit(job_id)
        else:  # run_job records its own failures; this is a bug in the queue itself
            log.error("tuning job %s raised outside run_job", job_id, exc_info=error)
            self._fail(job_id, "internal error while tuning; see server log")

    def _fail(self, job_id: int, reason: str) -> str:
        """Fail the job if it is running; return its status afterwards."""
        engine = make_engine(self.settings)
        try:
            with transaction(session_factory(engine)) as session:
                return fail_if_running(session, job_id, reason)
        finally:
            engine.dispose()

    def check(self) -> str | None:
        """Always None: the pool is part of this process."""
        return None

    def resend_unsent(self) -> None:
        """Nothing to do: submitting to the pool does not fail for want of a broker."""

    def shutdown(self) -> None:
        """Stop: running jobs are asked to stop (they go back to queued); queued ones stay."""
        with self._lock:
            self._closed = True
            self.stopping.set()
        self._pool.shutdown(wait=True, cancel_futures=True)


def make_queue(settings: Settings) -> JobQueue:
    """The queue ``settings.job_backend`` names: the local pool, or Celery workers."""
    if settings.job_backend == "local":
        return LocalJobQueue(settings)
    try:  # celery is an extra: imported only when it is used
        from .celery_app import CeleryJobQueue
    except ImportError:
        raise ValueError(
            "EXOTUNE_JOB_BACKEND=celery needs the celery extra: pip install 'exotune[celery]'"
        ) from None
    return CeleryJobQueue(settings)
