"""Tuning jobs on Celery: the app, its one task, and the queue that sends to it.

The task is :func:`~.runner.run_job` under the name ``exotune.run_tuning_job``; the
message carries only the job id, so a worker (``exotune worker``) leaves the same rows
behind as the local pool does.

Delivery is *at least once* and completion *exactly once*:

- ``task_acks_late`` and ``task_reject_on_worker_lost``: a message is acknowledged
  when the job function returns, so a worker that dies mid-job does not lose it. A
  pool process that dies is seen by its worker, which hands the message back at once;
  a whole worker that dies leaves it unacknowledged in Redis, and the broker delivers
  it again after ``celery_visibility_timeout_s`` (default one hour).
- ``worker_prefetch_multiplier=1``: a worker holds one message per pool process, so a
  long job does not keep others waiting behind it while another worker is idle.
- A delivery runs the job only if it moves the row from ``queued`` to ``running``
  (``runner._claim``); a second delivery of the same message, or a message sent twice,
  finds the job running or finished and does nothing. A run whose job was taken from it
  drops its result. So however often a message arrives, one result is written and at
  most one threshold set proposed.
- What brings a job back after its worker died is the server's sweep: a running job
  whose heartbeat is older than ``job_stale_s`` goes back to ``queued`` and is sent
  again (a redelivered message finds the job still ``running`` and is dropped). The
  visibility timeout must be longer than any job runs: a job that outlives it is
  delivered a second time, which is harmless (the claim) but holds a worker slot briefly.
"""

from __future__ import annotations

import logging
import threading

from celery import Celery

from ..settings import Settings
from .runner import run_job

log = logging.getLogger(__name__)
TASK_NAME = "exotune.run_tuning_job"


def make_celery(settings: Settings) -> Celery:
    """The Celery app of ``settings``: its broker, its queue and the tuning task."""
    app = Celery(
        "exotune",
        broker=settings.effective_celery_broker_url,
        backend=settings.effective_celery_result_backend,
        set_as_current=False,
    )
    app.conf.update(
        task_acks_late=True,
        task_reject_on_worker_lost=True,
        worker_prefetch_multiplier=1,
        task_ignore_result=True,  # the job's row is its result
        task_default_queue=settings.celery_queue,
        task_serializer="json",
        accept_content=["json"],
        broker_transport_options={"visibility_timeout": settings.celery_visibility_timeout_s},
        broker_connection_retry_on_startup=True,
        worker_hijack_root_logger=False,
    )

    @app.task(name=TASK_NAME)
    def run_tuning_job(job_id: int) -> None:
        """Run the tuning job ``job_id`` (does nothing unless it is queued)."""
        run_job(settings, job_id)

    return app


class CeleryJobQueue:
    """Jobs sent to Celery workers (``exotune worker``) through the broker."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.app = make_celery(settings)
        self._unsent: set[int] = set()  # jobs the broker did not take; sent again by the sweep
        self._lock = threading.Lock()

    def submit(self, job_id: int) -> None:
        """Send the job to the workers; if the broker is unreachable it stays queued."""
        if not self._send(job_id):
            log.error(
                "tuning job %s stays queued: the Celery broker is unreachable "
                "(it is sent again once the broker answers)",
                job_id,
                exc_info=True,
            )
            with self._lock:
                self._unsent.add(job_id)

    def resend_unsent(self) -> None:
        """Send the jobs the broker refused earlier (the server's sweep calls this)."""
        with self._lock:
            pending, self._unsent = sorted(self._unsent), set()
        for k, job_id in enumerate(pending):
            if not self._send(job_id):
                with self._lock:
                    self._unsent.update(pending[k:])
                return
            log.info("tuning job %s sent to the Celery broker after all", job_id)

    def _send(self, job_id: int) -> bool:
        try:
            self.app.send_task(TASK_NAME, args=[job_id], queue=self.settings.celery_queue)
        except Exception:  # kombu's errors vary by transport; the job row is unharmed
            return False
        return True

    def check(self) -> str | None:
        """Why the broker cannot take jobs now (a sentence), or None; blocks up to 2 s."""
        try:
            with self.app.connection_for_write() as connection:
                connection.ensure_connection(max_retries=1, interval_start=0, timeout=2)
        except Exception as exc:  # kombu's errors vary by transport
            return f"the Celery broker is unreachable ({exc.__class__.__name__})."
        return None

    def shutdown(self) -> None:
        """Close the broker connections; running jobs belong to the workers and go on."""
        self.app.close()
