"""The app's side of the cross-process fan-out: a :class:`RedisBridge` when Redis is configured.

Kept apart from redis_bridge.py so that a server without ``EXOTUNE_REDIS_URL`` never imports
redis (an optional extra). The app's lifespan starts the bridge and attaches the live hub;
the device channel's lifespan (push/__init__.py) attaches the twin hub to the same bridge.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from ..settings import Settings
from .channels import RelayedHub
from .hub import TwinHub
from .live import LiveHub

if TYPE_CHECKING:
    from .redis_bridge import RedisBridge


async def start(settings: Settings, live_hub: LiveHub) -> RedisBridge | None:
    """With ``redis_url``: a started bridge carrying ``live_hub``'s messages; else None."""
    if settings.redis_url is None:
        return None
    from .redis_bridge import RedisBridge  # the redis extra, needed only here

    bridge = RedisBridge(settings.redis_url)
    _carry(bridge, live_hub)
    bridge.on_restored(live_hub.relay_restored)
    await bridge.start()
    return bridge


def attach_twin(bridge: RedisBridge | None, twin_hub: TwinHub) -> None:
    """Carry ``twin_hub``'s notifications over ``bridge`` too (nothing without a bridge)."""
    if bridge is not None:
        _carry(bridge, twin_hub)


def _carry(bridge: RedisBridge, hub: RelayedHub) -> None:
    """Send the hub's events over the bridge, and hand it the other processes' on its channel."""
    hub.attach(bridge)
    bridge.on(hub.channel, hub.receive)


async def stop(bridge: RedisBridge | None) -> None:
    """Stop the bridge, if there is one."""
    if bridge is not None:
        await bridge.stop()


def check(bridge: RedisBridge | None) -> str | None:
    """Why the bridge's Redis is unreachable (a sentence for /readyz), or None."""
    return None if bridge is None else bridge.check()
