"""In-process fan-out of live trial events (chunks, labels, stop) to WebSocket subscribers.

Each subscriber of a trial has a bounded queue. :meth:`LiveHub.publish` may be called from
any thread (ingestion publishes from its worker thread, routes from their background
tasks, after the commit); it hands the message to the event loop with
``call_soon_threadsafe`` and returns at once. It is a no-op while nobody watches the trial
or the hub is not started. A subscriber whose queue is full is *overflowed*: it gets no
more messages, and its socket is closed with 1013 (the page reconnects and refetches).

Only this process's events reach its subscribers unless a relay is attached
(:meth:`LiveHub.attach`, with ``EXOTUNE_REDIS_URL``: push/relay.py): then every
message also goes to the other processes, and theirs arrive through :meth:`LiveHub.receive`.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import Iterator
from typing import Any

from .channels import LIVE_CHANNEL, RelayedHub

Message = dict[str, Any]

QUEUE_SIZE = 256

RELAY_LOST = "Messages of other server processes may be lost; reconnect and fetch the trial again."


class LiveOverflowError(Exception):
    """The subscriber fell more than the queue size behind: it must reconnect and refetch.

    ``reason``, when set, says why else (the relay to other processes was down).
    """

    def __init__(self, reason: str | None = None) -> None:
        super().__init__(reason or "overflowed")
        self.reason = reason


class Subscription:
    """One subscriber's queue of messages of one trial."""

    def __init__(self, trial_id: int, *, maxsize: int = QUEUE_SIZE) -> None:
        self.trial_id = trial_id
        self.overflowed = False
        self.reason: str | None = None
        self._queue: asyncio.Queue[Message | None] = asyncio.Queue(maxsize=maxsize)

    def offer(self, message: Message) -> bool:
        """Queue a message (on the loop); False when the queue was full (now overflowed)."""
        try:
            self._queue.put_nowait(message)
        except asyncio.QueueFull:
            self.overflow()
            return False
        return True

    def overflow(self, reason: str | None = None) -> None:
        """Give up on this subscriber (on the loop): it must reconnect and refetch."""
        self.overflowed, self.reason = True, reason
        while not self._queue.empty():  # drop the backlog: the client refetches anyway
            self._queue.get_nowait()
        self._queue.put_nowait(None)  # wakes a waiting reader

    async def next(self, *, timeout_s: float) -> Message | None:
        """The next message, or None after ``timeout_s``; LiveOverflowError once overflowed."""
        if self.overflowed:
            raise LiveOverflowError(self.reason)
        try:
            async with asyncio.timeout(timeout_s):
                message = await self._queue.get()
        except TimeoutError:
            return None
        if message is None:
            raise LiveOverflowError(self.reason)
        return message


class LiveHub(RelayedHub):
    """Per-trial sets of subscribers, fed from any thread through the event loop.

    Stopped (no loop), it drops every message, the other processes' share included.
    """

    channel = LIVE_CHANNEL

    def __init__(self, *, queue_size: int = QUEUE_SIZE) -> None:
        super().__init__()
        self.queue_size = queue_size
        self._subscribers: dict[int, set[Subscription]] = {}

    def wants(self, trial_id: int) -> bool:
        """Whether a message of this trial would reach anyone (any thread).

        True when a page of this process watches the trial, or another process's might (a
        relay is attached). Ingestion asks before it builds a chunk's message: most chunks
        are watched by nobody.
        """
        return self._loop is not None and (self._relay is not None or trial_id in self._subscribers)

    def publish(self, trial_id: int, message: Message) -> None:
        """Send a message to the trial's subscribers (any thread; never blocks)."""
        loop = self._loop
        if loop is None:
            return
        if self._relay is not None:  # other processes may watch the trial: always send
            self._relay_publish(f"{trial_id}|{json.dumps(message, allow_nan=False)}")
        if trial_id not in self._subscribers:
            return
        with contextlib.suppress(RuntimeError):  # the loop closed: nobody listens any more
            loop.call_soon_threadsafe(self._deliver, trial_id, message)

    def receive(self, payload: str) -> None:
        """Deliver another process's message (``<trial id>|<json>``; on the loop)."""
        trial_id_text, _, body = payload.partition("|")
        trial_id = int(trial_id_text)
        if self._loop is not None and trial_id in self._subscribers:  # else: parse nothing
            self._deliver(trial_id, json.loads(body))

    def relay_restored(self) -> None:
        """Other processes' messages were lost in an outage: every subscriber must refetch."""
        for subscribers in list(self._subscribers.values()):
            for subscription in list(subscribers):
                subscription.overflow(RELAY_LOST)
                self._remove(subscription)

    def _deliver(self, trial_id: int, message: Message) -> None:
        for subscription in list(self._subscribers.get(trial_id, ())):
            if not subscription.offer(message):
                self._remove(subscription)

    def _remove(self, subscription: Subscription) -> None:
        subscribers = self._subscribers.get(subscription.trial_id)
        if subscribers is None:
            return
        subscribers.discard(subscription)
        if not subscribers:
            del self._subscribers[subscription.trial_id]

    @contextlib.contextmanager
    def subscribe(self, trial_id: int) -> Iterator[Subscription]:
        """Receive the trial's messages while inside (enter and leave on the event loop)."""
        subscription = Subscription(trial_id, maxsize=self.queue_size)
        self._subscribers.setdefault(trial_id, set()).add(subscription)
        try:
            yield subscription
        finally:
            self._remove(subscription)

    def subscribers(self, trial_id: int) -> int:
        """How many subscribers watch this trial now."""
        return len(self._subscribers.get(trial_id, ()))
