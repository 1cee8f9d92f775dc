"""Device delivery: the twin's long-poll hub and the optional MQTT publisher.

:func:`lifespan` is the device channel's part of the app's lifespan (the device-state
router carries it; FastAPI merges a router's lifespan into the app's, after the app's own
start-up: migrations first). It loads the signing key once, starts the hub, the twin's
cache and the audit-log watch that keeps it current (twin_cache.py, twin_watch.py) and, with
``EXOTUNE_MQTT_URL``, the MQTT publisher, and keeps them on ``app.state``; with
``EXOTUNE_REDIS_URL`` the hub's notifications also reach the other API processes.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI

from ..db.engine import background_engine, session_factory
from ..services import signing
from ..settings import Settings
from .hub import TwinHub
from .mqtt import MqttPublisher
from .relay import attach_twin
from .twin_cache import TwinCache
from .twin_watch import TwinWatch

__all__ = ["MqttPublisher", "TwinCache", "TwinHub", "lifespan"]


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Signing key, twin hub and MQTT publisher on ``app.state`` for the app's lifetime."""
    settings: Settings = app.state.settings
    key = await asyncio.to_thread(signing.load_or_create, settings.effective_signing_key_file)
    hub = TwinHub()
    hub.start(asyncio.get_running_loop())
    cache = TwinCache(hub, max_age_s=settings.twin_cache_max_age_s)
    watched = session_factory(background_engine(settings, app.state.engine))
    watch = TwinWatch(watched, hub, cache, interval_s=settings.twin_watch_s)
    watch.start()
    attach_twin(getattr(app.state, "redis_bridge", None), hub)  # the app's lifespan made it
    publisher = None
    if settings.mqtt_url is not None:
        publisher = MqttPublisher(
            settings.mqtt_url,
            sessions=app.state.sessions,
            key=key,
            accept_reports=settings.mqtt_accept_reports,
        )
        hub.add_listener(publisher.notify)
        publisher.start()
    app.state.signing_key, app.state.twin_hub, app.state.mqtt = key, hub, publisher
    app.state.twin_cache, app.state.twin_watch = cache, watch
    try:
        yield
    finally:
        await watch.stop()
        hub.stop()
        if publisher is not None:
            await asyncio.to_thread(publisher.stop)
