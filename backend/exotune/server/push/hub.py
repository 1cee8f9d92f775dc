"""In-process wake-ups for the device twin: a version counter per device, and listeners.

Routes call :meth:`TwinHub.notify` with the devices whose desired state a committed change
may have altered (``db.engine.after_commit``: after the commit, before the answer is sent,
so whoever got the answer finds the device notified). Waiting long-polls wake at once;
listeners (the MQTT publisher) hear of it too; the twin's answers kept in memory
(push/twin_cache.py) compare their device's :meth:`TwinHub.stamp` and are read again. The
hub only says "look again": what the desired state *is* always comes from the database, so
a wasted wake-up costs one read. A change made by another process reaches this one through
a relay (``EXOTUNE_REDIS_URL``: push/relay.py; :meth:`TwinHub.receive`, without calling the
listeners: the notifying process's MQTT publisher has published already) or from the audit
log (push/twin_watch.py: :meth:`TwinHub.wake_local`, :meth:`TwinHub.wake_all`).

A notification from a worker thread reaches the loop by ``call_soon_threadsafe``, ahead of
the route's own completion, which comes the same way: the version changes before the
answer of the route that notified is sent.

The waiting side runs on the event loop; ``notify`` may be called from any thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable, Iterator

from ..errors import RateLimitedError
from .channels import TWIN_CHANNEL, RelayedHub

Listener = Callable[[frozenset[int]], None]


class TwinHub(RelayedHub):
    """Per-device change counters that waiting requests can await, and a waiter cap.

    Stopped (no loop), a notification only reaches the listeners.
    """

    channel = TWIN_CHANNEL

    def __init__(self, *, max_waiters_per_device: int = 2) -> None:
        super().__init__()
        self.max_waiters_per_device = max_waiters_per_device
        self.generation = 0  # bumped by every notification, whichever devices it names
        self.epoch = 0  # bumped by a notification of every device (wake_all)
        self._versions: Counter[int] = Counter()
        self._events: dict[int, asyncio.Event] = {}
        self._deadlines: defaultdict[int, list[float]] = defaultdict(list)
        self._listeners: list[Listener] = []

    def add_listener(self, listener: Listener) -> None:
        """Call ``listener(device_ids)`` on every notification (from the notifying thread)."""
        self._listeners.append(listener)

    def notify(self, device_ids: Iterable[int]) -> None:
        """Say that these devices' desired state may have changed (call after the commit)."""
        ids = frozenset(device_ids)
        if not ids:
            return
        for listener in self._listeners:
            listener(ids)
        self._relay_publish(",".join(map(str, sorted(ids))))
        self._wake_soon(ids)

    def receive(self, payload: str) -> None:
        """Wake the waiters of another process's notification (``<id>,<id>,…``; on the loop)."""
        self.wake_local(frozenset(int(part) for part in payload.split(",")))

    def wake_local(self, device_ids: Iterable[int]) -> None:
        """Wake this process's waiters of these devices, without the listeners or the relay.

        For changes another process made, heard of by the relay or read from the audit log
        (push/twin_watch.py): that process told its own listeners.
        """
        ids = frozenset(device_ids)
        if ids:
            self._wake_soon(ids)

    def wake_all(self) -> None:
        """Say that every device's desired state may have changed (in this process only)."""
        loop = self._loop
        if loop is None:
            self.epoch += 1
        elif _on(loop):
            self._wake_every()
        else:
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._wake_every)

    def _wake_every(self) -> None:
        self.generation += 1
        self.epoch += 1
        events, self._events = self._events, {}
        for event in events.values():
            event.set()

    def _wake_soon(self, ids: frozenset[int]) -> None:
        loop = self._loop
        if loop is None:
            return
        if _on(loop):
            self._wake(ids)
        else:
            with contextlib.suppress(RuntimeError):  # the loop closed: nobody waits any more
                loop.call_soon_threadsafe(self._wake, ids)

    def _wake(self, ids: frozenset[int]) -> None:
        self.generation += 1
        for device_id in ids:
            self._versions[device_id] += 1
            event = self._events.pop(device_id, None)
            if event is not None:
                event.set()

    def version(self, device_id: int) -> int:
        """How many notifications named this device so far (in this process)."""
        return self._versions[device_id]

    def stamp(self, device_id: int) -> tuple[int, int]:
        """What changes with every notification of this device: (epoch, version).

        What was read of a device when its stamp was ``s`` may be kept while its stamp is
        still ``s`` (push/twin_cache.py).
        """
        return self.epoch, self._versions[device_id]

    async def wait(self, device_id: int, *, seen: int, timeout_s: float) -> None:
        """Return when the device's version differs from ``seen``, or after ``timeout_s``.

        A :meth:`wake_all` also ends the wait (the caller compares versions or stamps).
        """
        if self._versions[device_id] != seen or timeout_s <= 0:
            return
        event = self._events.setdefault(device_id, asyncio.Event())
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(timeout_s):
                await event.wait()

    @contextlib.contextmanager
    def waiting(self, device_id: int, *, until: float) -> Iterator[None]:
        """Hold one of the device's waiter slots until ``until`` (time.monotonic); else 429."""
        deadlines = self._deadlines[device_id]
        if len(deadlines) >= self.max_waiters_per_device:
            retry_after_s = max(1, math.ceil(min(deadlines) - time.monotonic()))
            raise RateLimitedError(
                f"This device already has {len(deadlines)} waiting requests for its state "
                f"(at most {self.max_waiters_per_device}); retry in {retry_after_s} s.",
                retry_after_s=retry_after_s,
            )
        deadlines.append(until)
        try:
            yield
        finally:
            deadlines.remove(until)
            if not deadlines:
                del self._deadlines[device_id]

    def waiters(self, device_id: int) -> int:
        """How many requests wait for this device's state now."""
        return len(self._deadlines.get(device_id, ()))


def _on(loop: asyncio.AbstractEventLoop) -> bool:
    """Whether this code runs on ``loop`` (else in another thread)."""
    try:
        return asyncio.get_running_loop() is loop
    except RuntimeError:
        return False
