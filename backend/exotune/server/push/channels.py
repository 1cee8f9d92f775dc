"""What the hubs and the cross-process relay share: the channel names and the hubs' lifecycle.

The hubs (:class:`~.hub.TwinHub`, :class:`~.live.LiveHub`) and the Redis bridge
(:mod:`.redis_bridge`) import this module and not each other: a hub knows its channel and
sends through any :class:`Relay`; the bridge knows the channels; relay.py wires them.
"""

from __future__ import annotations

import asyncio
from abc import ABC, abstractmethod
from typing import ClassVar, Protocol

LIVE_CHANNEL = "live"  # live trial messages: ``<trial id>|<json>``
TWIN_CHANNEL = "twin"  # device-twin wake-ups: ``<id>,<id>,…``
CHANNELS = (LIVE_CHANNEL, TWIN_CHANNEL)


class Relay(Protocol):
    """Where a hub sends what it publishes, for the other processes."""

    def publish(self, channel: str, payload: str) -> None:
        """Send ``payload`` to the other processes' handlers of ``channel`` (any thread)."""


class RelayedHub(ABC):
    """A hub bound to the event loop it serves, whose events may also go to other processes.

    ``start``/``stop`` bind and forget the loop; ``attach`` adds a relay, and what the
    other processes sent on the hub's ``channel`` comes back through :meth:`receive`.
    """

    channel: ClassVar[str]

    def __init__(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        self._relay: Relay | None = None

    def attach(self, relay: Relay) -> None:
        """Also send every event to the other processes, through ``relay``."""
        self._relay = relay

    def start(self, loop: asyncio.AbstractEventLoop) -> None:
        """Bind the hub to the loop its waiters or subscribers run on."""
        self._loop = loop

    def stop(self) -> None:
        """Forget the loop: later events reach nobody waiting in this process."""
        self._loop = None

    @abstractmethod
    def receive(self, payload: str) -> None:
        """Deliver another process's event (on the loop)."""

    def _relay_publish(self, payload: str) -> None:
        """Send ``payload`` to the other processes, when a relay is attached."""
        if self._relay is not None:
            self._relay.publish(self.channel, payload)
