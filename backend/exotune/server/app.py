"""``create_app(settings)``: the FastAPI application (routers, error handler, lifespan)."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline
from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError

from .. import __version__
from .api import API_PREFIX
from .api import audit as audit_api
from .api import auth as auth_api
from .api import clock as clock_api
from .api import devices as devices_api
from .api import exports as exports_api
from .api import ingest as ingest_api
from .api import jobs as jobs_api
from .api import labels as labels_api
from .api import live as live_api
from .api import plots as plots_api
from .api import reports as reports_api
from .api import sessions as sessions_api
from .api import subjects as subjects_api
from .api import threshold_sets as threshold_sets_api
from .api import trials as trials_api
from .api import twin as twin_api
from .api import users as users_api
from .db.engine import make_engine, session_factory, transaction
from .db.migrate import current_revision, head_revision, upgrade
from .frontend import mount_frontend
from .handlers import install_error_handlers
from .jobs.queue import JobQueue, make_queue
from .metrics import Metrics, install_metrics_route
from .middleware import BodyLimitMiddleware
from .observability import RequestObservabilityMiddleware, configure_logging
from .push import relay
from .push.live import LiveHub
from .services import jobs as jobs_service
from .settings import Settings

log = logging.getLogger(__name__)


def create_app(settings: Settings | None = None, *, migrate: bool | None = None) -> FastAPI:
    """Build the app for ``settings``.

    ``migrate`` upgrades the schema at start-up; by default only for the embedded
    SQLite database (production runs ``exotune db upgrade`` before serving).
    """
    settings = settings or Settings()
    # json: also when uvicorn runs the factory itself (`uvicorn --factory`, docker-compose.yml).
    configure_logging(settings.log_format)
    engine = make_engine(settings)
    do_migrate = settings.is_embedded if migrate is None else migrate

    def recover_jobs(queue: JobQueue, *, at_start: bool) -> None:
        """Re-queue running jobs whose heartbeat stopped and submit them (at start: all queued)."""
        try:
            with transaction(app.state.sessions) as session:
                requeued, queued = jobs_service.recover(session, stale_s=settings.job_stale_s)
        except SQLAlchemyError:  # no database or no schema yet: /readyz reports it
            log.warning("tuning-job recovery skipped: the database is not ready", exc_info=True)
            return
        for job_id in queued if at_start else requeued:
            queue.submit(job_id)

    async def sweep(queue: JobQueue) -> None:
        """Every ``job_stale_s / 2``: a job whose worker stopped beating goes back to the queue,
        and jobs the broker could not take are sent again."""
        while True:
            await asyncio.sleep(settings.job_stale_s / 2)
            await asyncio.to_thread(recover_jobs, queue, at_start=False)
            await asyncio.to_thread(queue.resend_unsent)  # jobs a broker outage kept back

    @asynccontextmanager
    async def lifespan(_app: FastAPI) -> AsyncIterator[None]:
        if do_migrate:
            upgrade(engine)
        live_hub: LiveHub = _app.state.live_hub
        live_hub.start(asyncio.get_running_loop())
        _app.state.redis_bridge = await relay.start(settings, live_hub)  # None without Redis
        queue = make_queue(settings)  # settings.job_backend: the local pool or Celery
        _app.state.job_queue = queue
        # Jobs left running by a previous process are re-queued with a reason (never
        # left running); they and the jobs still queued go to the new queue.
        recover_jobs(queue, at_start=True)
        sweeper = asyncio.create_task(sweep(queue))
        try:
            yield
        finally:
            live_hub.stop()
            await relay.stop(_app.state.redis_bridge)
            sweeper.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sweeper
            await asyncio.to_thread(queue.shutdown)
            engine.dispose()

    # FastAPIOffline: /docs and /redoc from packaged assets, not a CDN (clinics may be offline).
    app = FastAPIOffline(
        title="exotune",
        version=__version__,
        description="Personalized locomotion-transition detection for lower-limb exoskeletons.",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessions = session_factory(engine)
    app.state.live_hub = LiveHub()  # started with the event loop, in the lifespan
    app.state.redis_bridge = None  # with EXOTUNE_REDIS_URL: the lifespan's RedisBridge

    install_error_handlers(app)
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    # Outside the body limit, so a refused upload is logged and counted too.
    app.state.metrics = Metrics(engine)
    app.add_middleware(RequestObservabilityMiddleware, metrics=app.state.metrics)
    if settings.metrics_enabled:
        install_metrics_route(app, app.state.metrics)
    for router in (
        auth_api.router,
        users_api.router,
        subjects_api.router,
        devices_api.router,
        sessions_api.router,
        trials_api.router,
        live_api.router,
        labels_api.router,
        ingest_api.router,
        twin_api.router,
        clock_api.router,
        audit_api.router,
        threshold_sets_api.router,
        jobs_api.router,
        plots_api.router,
        exports_api.router,
        reports_api.router,
    ):
        app.include_router(router, prefix=API_PREFIX)

    @app.get("/healthz", tags=["ops"])
    def healthz() -> dict[str, str]:
        """Report that the process is alive."""
        return {"status": "ok"}

    @app.get("/readyz", tags=["ops"])
    def readyz() -> JSONResponse:
        """Ready (200) when the database is reachable with a current schema, and Redis and
        the job broker when configured; 503 with the reason otherwise. The MQTT broker's
        state is reported (``mqtt``) but only degrades: devices can long-poll instead."""
        try:
            with engine.connect() as connection:
                connection.execute(text("SELECT 1"))
            current, head = current_revision(engine), head_revision()
        except Exception as exc:  # any failure means "not ready"; the reason is in the body
            return JSONResponse(
                {
                    "status": "unavailable",
                    "detail": f"database unreachable: {exc.__class__.__name__}",
                },
                status_code=503,
            )
        body = {"status": "ok", "schema": current, "schema_head": head}
        if current != head:
            body |= {
                "status": "unavailable",
                "detail": "database schema is not current; run `exotune db upgrade`",
            }
            return JSONResponse(body, status_code=503)
        if (problem := relay.check(app.state.redis_bridge)) is not None:
            return JSONResponse(body | {"status": "unavailable", "detail": problem}, 503)
        if (problem := app.state.job_queue.check()) is not None:
            return JSONResponse(body | {"status": "unavailable", "detail": problem}, 503)
        mqtt = getattr(app.state, "mqtt", None)
        if mqtt is not None:
            # Not a reason to take this process out of service: without the broker, devices
            # long-poll this very process for their thresholds (docs/deployment.md).
            body["mqtt"] = "connected" if mqtt.client.is_connected() else "disconnected"
            if body["mqtt"] != "connected":
                body |= {
                    "status": "degraded",
                    "detail": f"the MQTT broker {mqtt.address} is unreachable; devices "
                    "receive their thresholds by long-polling until it is back",
                }
        return JSONResponse(body)

    mount_frontend(app)  # last: "/" and the /static mount
    return app
