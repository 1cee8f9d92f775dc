"""The job queue: a Protocol, and a local thread pool in the server process.

A queue gets only a job id; the job function reloads everything from the database,
so a Celery implementation can call the same :func:`~.runner.run_job` later.
"""

from __future__ import annotations

import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Protocol

from ..settings import Settings
from .runner import run_job


class JobQueue(Protocol):
    """Where committed jobs go to be run."""

    def submit(self, job_id: int) -> None:
        """Run the job with this id (its row is committed already)."""

    def shutdown(self) -> None:
        """Stop taking jobs; ask running ones to stop and wait for them."""


class LocalJobQueue:
    """Jobs in a thread pool of the server process (``settings.job_workers`` at once).

    Threads, not processes: the numeric work runs in numpy/scikit-learn with BLAS
    limited to one thread per job, and the job function opens its own database engine.
    """

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.stopping = threading.Event()
        self._pool = ThreadPoolExecutor(settings.job_workers, thread_name_prefix="exotune-job")
        self.futures: dict[int, Future[None]] = {}

    def submit(self, job_id: int) -> None:
        """Run the job in the pool."""
        self.futures[job_id] = self._pool.submit(run_job, self.settings, job_id, self.stopping)

    def shutdown(self) -> None:
        """Stop: queued jobs stay queued in the database (re-submitted at start-up)."""
        self.stopping.set()
        self._pool.shutdown(wait=True, cancel_futures=True)
