"""``create_app(settings)``: the FastAPI application, built in named steps.

The steps, in order: the database (engine and session factory on ``app.state``), the live
hub, error handlers and middleware, the API routers (in a fixed order: several share the
``/device`` prefix), the operations routes (/healthz, /readyz) and last the frontend. The
lifespan migrates (embedded SQLite by default), starts the live hub and its Redis relay,
makes the job queue and recovers the jobs a previous process left, and sweeps stale ones.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Callable
from contextlib import AbstractAsyncContextManager, asynccontextmanager

from fastapi import APIRouter, FastAPI
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline
from sqlalchemy import Engine, text
from sqlalchemy.exc import SQLAlchemyError
from uvicorn.middleware.proxy_headers import ProxyHeadersMiddleware

from .. import __version__
from . import openapi_doc
from .admission import AdmissionMiddleware, Places, default_capacity
from .api import API_PREFIX
from .api import audit as audit_api
from .api import auth as auth_api
from .api import clock as clock_api
from .api import contract as contract_api
from .api import devices as devices_api
from .api import exploration as exploration_api
from .api import exports as exports_api
from .api import ingest as ingest_api
from .api import jobs as jobs_api
from .api import labels as labels_api
from .api import live as live_api
from .api import personalization as personalization_api
from .api import plots as plots_api
from .api import reports as reports_api
from .api import scoreboard as scoreboard_api
from .api import sessions as sessions_api
from .api import stream as stream_api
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
from .jobs.step_sweep import sweep_runs
from .metrics import Metrics, install_metrics_route
from .middleware import BodyLimitMiddleware, NoSniffMiddleware
from .observability import RequestObservabilityMiddleware, configure_logging
from .push import MqttPublisher, mqtt_chunks, relay
from .push.live import LiveHub
from .services import exploration_end
from .services import jobs as jobs_service
from .services.shadow import ShadowService
from .settings import Settings

log = logging.getLogger(__name__)
#: How often the personalization sweep looks for due steps (also woken by labels-done).
STEP_SWEEP_S = 1.0


# Included in this order, each under API_PREFIX (ingest, stream and twin serve /device). The
# device channel comes first: a request is matched against the routes in order, and its
# routes take most of the requests (docs/benchmarks.md, "Device twin").
ROUTERS: tuple[APIRouter, ...] = (
    twin_api.router,  # the polls: the most requests
    ingest_api.router,
    stream_api.router,
    clock_api.router,
    contract_api.router,  # the device channel's AsyncAPI and JSON Schemas
    auth_api.router,
    users_api.router,
    subjects_api.router,
    devices_api.router,
    sessions_api.router,
    trials_api.router,
    live_api.router,
    labels_api.router,
    audit_api.router,
    threshold_sets_api.router,
    jobs_api.router,
    personalization_api.router,
    plots_api.router,
    exports_api.router,
    reports_api.router,
    exploration_api.router,
    scoreboard_api.router,
)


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
    # FastAPIOffline: /docs and /redoc from packaged assets, not a CDN (clinics may be offline).
    app = FastAPIOffline(
        title="exotune",
        version=__version__,
        description="Personalized locomotion-transition detection for lower-limb exoskeletons.",
        lifespan=_lifespan(settings, engine, migrate=do_migrate),
    )
    _add_database(app, settings, engine)
    _add_live_hub(app)
    install_error_handlers(app)
    openapi_doc.install(app)
    _add_middleware(app, settings, engine)
    _include_routers(app)
    _add_ops_routes(app, engine)
    mount_frontend(app)  # last: "/" and the /static mount
    return app


def _add_database(app: FastAPI, settings: Settings, engine: Engine) -> None:
    """The settings, the engine and the session factory, on ``app.state``."""
    app.state.settings = settings
    app.state.engine = engine
    app.state.sessions = session_factory(engine)


def _add_live_hub(app: FastAPI) -> None:
    """The live hub (started with the event loop, in the lifespan) and its Redis bridge slot."""
    app.state.live_hub = LiveHub()
    app.state.step_wake = asyncio.Event()  # set: the personalization sweep runs now
    app.state.redis_bridge = None  # with EXOTUNE_REDIS_URL: the lifespan's RedisBridge
    # Replays stored chunks through a run's candidate (its worker starts with the first chunk).
    app.state.shadow = ShadowService(app.state.sessions)


def _add_middleware(app: FastAPI, settings: Settings, engine: Engine) -> None:
    """Admission, the body limit, nosniff, request logging with metrics, trusted proxies.

    Starlette runs the last added outermost: a proxy's forwarded address first, then the
    request's log line and metrics, nosniff on every answer, the body limit, and innermost the
    admission (admission.py), so every refusal is logged, counted and carries the headers.
    """
    app.state.places = Places(  # taken by each request's database session (deps.py)
        settings.api_max_concurrent
        or default_capacity(settings.db_pool_size, settings.db_max_overflow),
        wait_s=settings.api_admission_wait_s,
    )
    app.add_middleware(AdmissionMiddleware, max_per_caller=settings.api_max_inflight_per_caller)
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes)
    app.add_middleware(NoSniffMiddleware)  # on refusals of the body limit too
    # Outside the body limit, so a refused upload is logged and counted too.
    app.state.metrics = Metrics(engine)
    app.add_middleware(RequestObservabilityMiddleware, metrics=app.state.metrics)
    if settings.metrics_enabled:
        install_metrics_route(app, app.state.metrics)
    if settings.trusted_proxy_list:
        # Outermost: the client's address and scheme are the forwarded ones, but only for a
        # peer named in EXOTUNE_TRUSTED_PROXIES (uvicorn's own --proxy-headers is turned off
        # by `exotune serve` and the deployment files, so this setting alone decides).
        app.add_middleware(ProxyHeadersMiddleware, trusted_hosts=settings.trusted_proxy_list)


def _include_routers(app: FastAPI) -> None:
    """Every API router under ``/api/v1``, in the order of ``ROUTERS``."""
    for router in ROUTERS:
        app.include_router(router, prefix=API_PREFIX)


def _lifespan(
    settings: Settings, engine: Engine, *, migrate: bool
) -> Callable[[FastAPI], AbstractAsyncContextManager[None]]:
    """Start-up and shut-down: migrations, the live hub and its relay, the job queue."""

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if migrate:
            upgrade(engine)
        if not settings.exploration_trials:
            _end_explorations(app)
        live_hub: LiveHub = app.state.live_hub
        live_hub.start(asyncio.get_running_loop())
        app.state.redis_bridge = await relay.start(settings, live_hub)  # None without Redis
        queue, sweeper = _start_job_queue(app, settings)
        stepper = asyncio.create_task(_step_sweep(app, queue))
        # Chunks over MQTT (None unless EXOTUNE_MQTT_ACCEPT_CHUNKS): after the live hub.
        app.state.mqtt_chunks = mqtt_chunks.start(settings, app.state)
        try:
            yield
        finally:
            if app.state.mqtt_chunks is not None:
                await asyncio.to_thread(app.state.mqtt_chunks.stop)
            await asyncio.to_thread(app.state.shadow.stop)
            live_hub.stop()
            await relay.stop(app.state.redis_bridge)
            await _stop_task(stepper)
            await _stop_job_queue(queue, sweeper)
            engine.dispose()

    return lifespan


def _start_job_queue(app: FastAPI, settings: Settings) -> tuple[JobQueue, asyncio.Task[None]]:
    """The job queue on ``app.state``, the jobs a previous process left, and their sweeper."""
    queue = make_queue(settings)  # settings.job_backend: the local pool or Celery
    app.state.job_queue = queue
    # Jobs left running by a previous process are re-queued with a reason (never
    # left running); they and the jobs still queued go to the new queue.
    _recover_jobs(app, settings, queue, at_start=True)
    return queue, asyncio.create_task(_sweep(app, settings, queue))


async def _stop_task(task: asyncio.Task[None]) -> None:
    task.cancel()
    with contextlib.suppress(asyncio.CancelledError):
        await task


async def _stop_job_queue(queue: JobQueue, sweeper: asyncio.Task[None]) -> None:
    """Stop the sweeper, then the queue."""
    await _stop_task(sweeper)
    await asyncio.to_thread(queue.shutdown)


async def _step_sweep(app: FastAPI, queue: JobQueue) -> None:
    """Every ``STEP_SWEEP_S``, and when woken (``app.state.step_wake``): make the due steps
    of the personalization runs (jobs/step_sweep.py)."""
    wake: asyncio.Event = app.state.step_wake
    while True:
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(wake.wait(), STEP_SWEEP_S)
        wake.clear()
        await asyncio.to_thread(sweep_runs, app.state.sessions, queue)


def _end_explorations(app: FastAPI) -> None:
    """Exploration trials are off: grants made while they were on end (none binds or is served)."""
    try:
        with transaction(app.state.sessions) as session:
            ended = exploration_end.on_turned_off(session)
    except SQLAlchemyError:  # no database or no schema yet: /readyz reports it
        log.warning("exploration grants not checked: the database is not ready", exc_info=True)
        return
    if ended:
        log.warning(
            "exploration trials are off: %d pending or in-force grant(s) expired", len(ended)
        )


def _recover_jobs(app: FastAPI, settings: Settings, queue: JobQueue, *, at_start: bool) -> None:
    """Re-queue running jobs whose heartbeat stopped and submit them (at start: all queued)."""
    try:
        with transaction(app.state.sessions) as session:
            requeued, queued = jobs_service.recover(session, stale_s=settings.job_stale_s)
    except SQLAlchemyError:  # no database or no schema yet: /readyz reports it
        log.warning("tuning-job recovery skipped: the database is not ready", exc_info=True)
        return
    for job_id in queued if at_start else requeued:
        queue.submit(job_id)


async def _sweep(app: FastAPI, settings: Settings, queue: JobQueue) -> None:
    """Every ``job_stale_s / 2``: a job whose worker stopped beating goes back to the queue,
    and jobs the broker could not take are sent again."""
    while True:
        await asyncio.sleep(settings.job_stale_s / 2)
        await asyncio.to_thread(_recover_jobs, app, settings, queue, at_start=False)
        await asyncio.to_thread(queue.resend_unsent)  # jobs a broker outage kept back


def _add_ops_routes(app: FastAPI, engine: Engine) -> None:
    """``/healthz`` (alive) and ``/readyz`` (database, schema, Redis, broker; MQTT degrades)."""

    @app.get("/healthz", tags=["ops"])
    async def healthz() -> dict[str, str]:
        """Report that the process is alive (on the event loop: no thread is needed)."""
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
        return JSONResponse(_with_mqtt(body, getattr(app.state, "mqtt", None)))


def _with_mqtt(body: dict[str, str | None], mqtt: MqttPublisher | None) -> dict[str, str | None]:
    """The ready body with the MQTT broker's state (``degraded`` while it is unreachable)."""
    if mqtt is None:
        return body
    # Not a reason to take this process out of service: without the broker, devices
    # long-poll this very process for their thresholds (docs/deployment.md).
    body["mqtt"] = "connected" if mqtt.client.is_connected() else "disconnected"
    if body["mqtt"] != "connected":
        body |= {
            "status": "degraded",
            "detail": f"the MQTT broker {mqtt.address} is unreachable; devices "
            "receive their thresholds by long-polling until it is back",
        }
    return body
