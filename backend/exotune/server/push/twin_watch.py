"""Changes nobody told this process about, read from the audit log once a second.

The routes of this process notify the twin hub after their commit, and with Redis the other
processes' notifications arrive too (push/relay.py). Changes made elsewhere — the command
line, an API process without Redis, a Redis outage — are in the audit log: every change of
what a device is served is audited in its own transaction (services/twin.py,
:func:`~exotune.server.services.twin.changes_since`). Each ``interval_s`` this task reads
the entries after the last one it saw — one indexed query, however many devices there
are — and wakes the devices they concern in this process (their kept answers become
stale, their long-polls look again). A change is therefore served everywhere within about
``interval_s`` without any device being re-read on a timer.

The same task stamps ``last_seen_at`` of the devices whose polls were answered from memory
(push/twin_cache.py), in one statement.

A database that does not answer is logged (once per outage) and retried at the next tick;
the twin keeps answering from what it holds, whose age is bounded by the cache's
``max_age_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging

from sqlalchemy.orm import Session, sessionmaker

from ..db.engine import transaction
from ..services import reported_state, twin
from .hub import TwinHub
from .twin_cache import TwinCache

log = logging.getLogger(__name__)


class TwinWatch:
    """The background task that follows the audit log for the twin hub of this process."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        hub: TwinHub,
        cache: TwinCache,
        *,
        interval_s: float,
    ) -> None:
        self.sessions = sessions
        self.hub = hub
        self.cache = cache
        self.interval_s = interval_s
        self.after_id: int | None = None  # the newest audit entry looked at
        self._task: asyncio.Task[None] | None = None
        self._failing = False

    def start(self) -> None:
        """Start following (on the running loop)."""
        self._task = asyncio.get_running_loop().create_task(self._run(), name="twin-watch")

    async def stop(self) -> None:
        """Stop following; the last unstamped polls are stamped."""
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        with contextlib.suppress(Exception):
            await asyncio.to_thread(self._stamp, self.cache.take_unstamped())

    async def _run(self) -> None:
        while True:
            try:
                await self.tick()
            except Exception as exc:  # the database is away: try again at the next tick
                if not self._failing:
                    log.warning("the twin cannot read the audit log for changes: %s", exc)
                self._failing = True
            else:
                if self._failing:
                    log.info("the twin reads the audit log for changes again")
                self._failing = False
            await asyncio.sleep(self.interval_s)

    async def tick(self) -> None:
        """Look at the audit log once, wake whom it concerns, stamp the polls seen."""
        if self.after_id is None:
            self.after_id = await asyncio.to_thread(self._watermark)
            # What was kept before the log was first read (or while it could not be) may
            # predate a change the watermark now covers: every device reads again.
            self.hub.wake_all()
        else:
            changes = await asyncio.to_thread(self._changes, self.after_id)
            if changes.every_device:
                self.hub.wake_all()
            else:
                self.hub.wake_local(changes.device_ids)
            self.after_id = changes.last_id
        unstamped = self.cache.take_unstamped()
        if unstamped:
            await asyncio.to_thread(self._stamp, unstamped)

    def _watermark(self) -> int:
        with transaction(self.sessions) as session:
            return twin.audit_watermark(session)

    def _changes(self, after_id: int) -> twin.Changes:
        with transaction(self.sessions) as session:
            return twin.changes_since(session, after_id=after_id)

    def _stamp(self, device_ids: set[int]) -> None:
        if device_ids:
            with transaction(self.sessions) as session:
                reported_state.stamp_seen(session, device_ids)
