"""Fan-out across API processes: the hubs' events over Redis pub/sub (``EXOTUNE_REDIS_URL``).

Without Redis each hub reaches only its own process. With it, every process runs one
:class:`RedisBridge`: the hubs hand it what they publish (``relay.publish``, any thread,
never blocking), it publishes that on a Redis channel, and it hands what *other* processes
published to the handler registered for the channel, on the event loop. Each message
carries the publishing bridge's ``origin``, so a process never delivers its own message
twice (its hub delivered it locally already).

Two channels: ``live`` (live trial messages, ``<origin>|<trial id>|<json>``; the trial id
comes first so a process that does not watch the trial drops it unparsed) and ``twin``
(device-twin wake-ups, ``<origin>|<id>,<id>,…``), named ``exotune:<db>:live`` and
``exotune:<db>:twin`` in Redis: pub/sub ignores the database number of the URL, so the
number is put in the names — two deployments on one Redis server (on different database
numbers) never see each other's events.

Redis is a courier, not a store: a message published while Redis is unreachable is lost
to the other processes (their device long-polls catch up by re-reading the database; their
live sockets are told to reconnect and refetch once the bridge is back, see
:meth:`LiveHub.relay_restored`). The bridge logs the outage, keeps serving in-process and
reconnects with exponential back-off.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import uuid
from collections.abc import Callable

import redis
import redis.asyncio as aioredis
from redis.asyncio.retry import Retry as AsyncRetry
from redis.backoff import NoBackoff
from redis.exceptions import RedisError

from .channels import CHANNELS

__all__ = ["Handler", "RedisBridge"]

log = logging.getLogger(__name__)

#: Messages waiting to be published before new ones are dropped (Redis slow or down).
MAX_PENDING = 1000
BACKOFF_MIN_S = 0.5
BACKOFF_MAX_S = 30.0
CONNECT_TIMEOUT_S = 2.0
HEALTH_CHECK_S = 10.0  # an idle subscription pings Redis this often (finds dead connections)

#: Called on the event loop with a message of another process (without the origin).
Handler = Callable[[str], None]


class RedisBridge:
    """One process's link to the others: publishes its hubs' events, delivers theirs.

    A :class:`~.channels.Relay` for the hubs.
    """

    def __init__(self, url: str, *, backoff_max_s: float = BACKOFF_MAX_S) -> None:
        self.url = url
        self.origin = uuid.uuid4().hex[:12]
        self.connected = False  # subscribed to the channels now
        self.backoff_max_s = backoff_max_s
        self._handlers: dict[str, Handler] = {}
        self._on_restored: list[Callable[[], None]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._pending: asyncio.Queue[tuple[str, str]] | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._dropped = 0
        self._client = aioredis.Redis.from_url(
            url, socket_connect_timeout=CONNECT_TIMEOUT_S, socket_keepalive=True
        )
        # No retries inside redis-py for the subscription: a lost connection must surface
        # here, so that the subscribers who may have missed messages are told (on_restored).
        self._subscriber = aioredis.Redis.from_url(
            url,
            socket_connect_timeout=CONNECT_TIMEOUT_S,
            socket_keepalive=True,
            health_check_interval=HEALTH_CHECK_S,
            retry=AsyncRetry(NoBackoff(), 0),
            client_name=f"exotune-bridge-{self.origin}",  # in CLIENT LIST
        )
        self._probe = redis.Redis.from_url(
            url, socket_connect_timeout=CONNECT_TIMEOUT_S, socket_timeout=CONNECT_TIMEOUT_S
        )
        db = self._client.connection_pool.connection_kwargs.get("db", 0)
        self.channels = {name: f"exotune:{db}:{name}" for name in CHANNELS}  # in Redis
        self._names = {real: name for name, real in self.channels.items()}

    def on(self, channel: str, handler: Handler) -> None:
        """Hand the other processes' messages on ``channel`` to ``handler`` (on the loop)."""
        if channel not in CHANNELS:
            raise ValueError(f"unknown channel {channel!r}")
        self._handlers[channel] = handler

    def on_restored(self, callback: Callable[[], None]) -> None:
        """Call ``callback()`` (on the loop) when the subscription is back after an outage."""
        self._on_restored.append(callback)

    async def start(self) -> None:
        """Subscribe and publish in tasks of the running loop (Redis may be down: retried)."""
        self._loop = asyncio.get_running_loop()
        self._pending = asyncio.Queue(maxsize=MAX_PENDING)
        self._tasks = [
            asyncio.create_task(self._subscribe_forever(), name="redis-bridge-subscribe"),
            asyncio.create_task(self._publish_forever(), name="redis-bridge-publish"),
        ]

    async def stop(self) -> None:
        """Stop both tasks and close the connections."""
        self._loop = None
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await task
        self._tasks = []
        self.connected = False
        await self._client.aclose()
        await self._subscriber.aclose()
        await asyncio.to_thread(self._probe.close)

    def publish(self, channel: str, payload: str) -> None:
        """Queue ``payload`` for ``channel`` (any thread; never blocks; dropped if stopped)."""
        loop = self._loop
        if loop is None:
            return
        with contextlib.suppress(RuntimeError):  # the loop closed
            loop.call_soon_threadsafe(
                self._enqueue, self.channels[channel], f"{self.origin}|{payload}"
            )

    def check(self) -> str | None:
        """Why Redis is not usable now (a sentence), or None; blocks up to a few seconds."""
        try:
            self._probe.ping()
        except (RedisError, OSError) as exc:
            return f"Redis at {_safe(self.url)} is unreachable ({exc.__class__.__name__})."
        return None

    def _enqueue(self, channel: str, message: str) -> None:
        if self._pending is None or not self.connected:
            self._dropped += 1  # nobody can be reached now; the outage is logged already
            return
        try:
            self._pending.put_nowait((channel, message))
        except asyncio.QueueFull:
            if self._dropped == 0:
                log.warning("Redis is too slow: dropping live messages for other processes")
            self._dropped += 1

    async def _publish_forever(self) -> None:
        assert self._pending is not None
        while True:
            channel, message = await self._pending.get()
            try:
                await self._client.publish(channel, message)
            except (RedisError, OSError):
                self._dropped += 1  # the subscriber side notices the outage and logs it

    async def _subscribe_forever(self) -> None:
        delay_s, lost = BACKOFF_MIN_S, False
        while True:
            pubsub = self._subscriber.pubsub(ignore_subscribe_messages=True)
            try:
                await pubsub.subscribe(*self.channels.values())
                self.connected = True
                if lost:
                    log.info(
                        "Redis at %s is back (%d messages dropped)", _safe(self.url), self._dropped
                    )
                    for callback in self._on_restored:
                        callback()
                delay_s, lost, self._dropped = BACKOFF_MIN_S, False, 0
                while True:
                    message = await pubsub.get_message(timeout=HEALTH_CHECK_S)
                    if message is not None and message["type"] == "message":
                        self._dispatch(message["channel"], message["data"])
            except (RedisError, OSError) as exc:
                if not lost:
                    log.warning(
                        "Redis at %s is unreachable (%s); events reach this process only, "
                        "retrying with back-off",
                        _safe(self.url),
                        exc.__class__.__name__,
                    )
                lost = True
            finally:
                self.connected = False
                with contextlib.suppress(RedisError, OSError):
                    await pubsub.aclose()
            await asyncio.sleep(delay_s)
            delay_s = min(delay_s * 2, self.backoff_max_s)

    def _dispatch(self, channel: bytes | str, data: bytes | str) -> None:
        name = self._names.get(channel.decode() if isinstance(channel, bytes) else channel, "")
        text = data.decode("utf-8") if isinstance(data, bytes) else data
        origin, _, payload = text.partition("|")
        handler = self._handlers.get(name)
        if origin == self.origin or handler is None:
            return  # our own message (the hub delivered it already), or nobody to tell
        try:
            handler(payload)
        except Exception:  # a malformed message must not end the subscription
            log.exception("dropped a malformed message on %s", name)


def _safe(url: str) -> str:
    """The URL without its password, for logs and /readyz."""
    scheme, sep, rest = url.partition("://")
    _userinfo, at, host = rest.rpartition("@")
    return f"{scheme}{sep}{host}" if at else url
