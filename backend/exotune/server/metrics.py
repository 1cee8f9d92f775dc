"""``/metrics`` in the Prometheus text format (docs/deployment.md, Observability).

Request and ingestion counters live in this process (one registry per app). Tuning-job
and device figures are read from the database when scraped (``DatabaseCollector``): jobs
run in worker processes or on Celery workers, whose counters would never reach this one,
and the database is the job's state anyway.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from datetime import timedelta
from typing import Any

from fastapi import FastAPI
from fastapi.responses import Response
from prometheus_client import (
    CONTENT_TYPE_LATEST,
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    generate_latest,
    multiprocess,
    values,
)
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily, Metric
from prometheus_client.registry import Collector
from sqlalchemy import Engine, case, func, literal_column, select
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.sql.elements import ColumnElement

from .db.base import utcnow
from .db.models import JOB_STATUSES, DeviceRow, TuningJobRow
from .services.reported_state import ONLINE_WINDOW

log = logging.getLogger(__name__)

REQUEST_BUCKETS_S = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)
JOB_BUCKETS_S = (10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1200.0, 1800.0, 3600.0, 7200.0)
FINISHED = ("succeeded", "failed")  # a cancelled job's duration says when someone clicked
# prometheus_client's multi-process mode (PROMETHEUS_MULTIPROC_DIR set before it was imported):
# every process writes its counters to files there, and a scrape of any process adds them up.
MULTIPROCESS = values.ValueClass is not values.MutexValue


class Metrics:
    """One app's registry: request and ingestion counters, and the database collector."""

    def __init__(self, engine: Engine, *, online_window: timedelta = ONLINE_WINDOW) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "exotune_http_requests",
            "HTTP requests answered, by method, route template and status.",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "exotune_http_request_duration_seconds",
            "Time from a request's arrival to the end of its response, by route template.",
            ["route"],
            buckets=REQUEST_BUCKETS_S,
            registry=self.registry,
        )
        self.samples = Counter(
            "exotune_ingested_samples",
            "Samples in newly stored chunks (identical re-sends not counted).",
            registry=self.registry,
        )
        self.chunks = Counter(
            "exotune_ingested_chunks",
            "Newly stored chunks (identical re-sends not counted).",
            registry=self.registry,
        )
        self.websockets_open = Gauge(
            "exotune_websockets_open",
            "WebSockets open now (live pages), by route template.",
            ["route"],
            multiprocess_mode="livesum",  # the open sockets of the processes alive now
            registry=self.registry,
        )
        self.websocket_sessions = Counter(
            "exotune_websocket_sessions",
            "WebSockets ended, by route template and close code (HTTP status if refused).",
            ["route", "code"],
            registry=self.registry,
        )
        self.database = DatabaseCollector(engine, online_window=online_window)
        self.registry.register(self.database)

    def observe_request(self, *, method: str, route: str, status: int, duration_s: float) -> None:
        """Count one answered request and its latency."""
        self.requests.labels(method=method, route=route, status=str(status)).inc()
        self.latency.labels(route=route).observe(duration_s)

    def websocket_opened(self, route: str) -> None:
        """Count a WebSocket as open."""
        self.websockets_open.labels(route=route).inc()

    def websocket_closed(self, route: str, *, code: int, was_open: bool) -> None:
        """Count a WebSocket's end (and no longer open, if it was accepted)."""
        if was_open:
            self.websockets_open.labels(route=route).dec()
        self.websocket_sessions.labels(route=route, code=str(code)).inc()

    def chunk_stored(self, n_samples: int) -> None:
        """Count one newly stored chunk of ``n_samples`` samples."""
        self.chunks.inc()
        self.samples.inc(n_samples)

    def exposition(self) -> bytes:
        """Every metric in the Prometheus text format (queries the database).

        In multi-process mode the counters are those of every process writing to the
        directory (all API workers of this host), read from their files.
        """
        if not MULTIPROCESS:
            return generate_latest(self.registry)
        registry = CollectorRegistry()
        multiprocess.MultiProcessCollector(registry)  # type: ignore[no-untyped-call]
        registry.register(self.database)
        return generate_latest(registry)


def _duration_s(dialect: str) -> ColumnElement[Any]:
    """``finished_at - started_at`` in seconds, in the database's own arithmetic."""
    started, finished = TuningJobRow.started_at, TuningJobRow.finished_at
    if dialect == "postgresql":
        return func.extract("epoch", finished - started)
    # SQLite stores the UTC times as ISO text; julianday reads them (days, fractional).
    return (func.julianday(finished) - func.julianday(started)) * literal_column("86400.0")


class DatabaseCollector(Collector):
    """Tuning jobs by status, finished jobs' durations by method, devices online."""

    def __init__(self, engine: Engine, *, online_window: timedelta) -> None:
        self.engine = engine
        self.online_window = online_window

    def describe(self) -> list[Metric]:
        """Nothing up front: collecting queries the database, which registration must not."""
        return []

    def collect(self) -> Iterator[Metric]:
        """Query the database; on failure only ``exotune_metrics_database_up 0``."""
        up = GaugeMetricFamily(
            "exotune_metrics_database_up",
            "1 when the database answered this scrape's queries, else 0.",
        )
        try:
            families = self._query()
        except SQLAlchemyError as exc:
            log.warning("metrics: the database did not answer (%s)", exc.__class__.__name__)
            up.add_metric([], 0.0)
            yield up
            return
        up.add_metric([], 1.0)
        yield up
        yield from families

    def _query(self) -> list[Metric]:
        duration = _duration_s(self.engine.dialect.name)
        with self.engine.connect() as connection:
            by_status = dict(
                connection.execute(
                    select(TuningJobRow.status, func.count()).group_by(TuningJobRow.status)
                ).all()
            )
            finished = (TuningJobRow.status.in_(FINISHED), TuningJobRow.started_at.is_not(None))
            bucket_columns = [
                func.sum(case((duration <= bound, 1), else_=0)) for bound in JOB_BUCKETS_S
            ]
            durations = connection.execute(
                select(TuningJobRow.method, func.count(), func.sum(duration), *bucket_columns)
                .where(*finished, TuningJobRow.finished_at.is_not(None))
                .group_by(TuningJobRow.method)
            ).all()
            online = connection.execute(
                select(func.count())
                .select_from(DeviceRow)
                .where(DeviceRow.last_seen_at >= utcnow() - self.online_window)
            ).scalar_one()

        jobs = GaugeMetricFamily(
            "exotune_tuning_jobs",
            'Tuning jobs by status (status="queued" is the queue depth).',
            labels=["status"],
        )
        for status in JOB_STATUSES:
            jobs.add_metric([status], float(by_status.get(status, 0)))
        histogram = HistogramMetricFamily(
            "exotune_tuning_job_duration_seconds",
            "Run time (start to finish) of succeeded and failed tuning jobs, by method.",
            labels=["method"],
        )
        for method, count, total, *in_buckets in durations:
            histogram.add_metric([method], _buckets(in_buckets, int(count)), float(total or 0.0))
        devices = GaugeMetricFamily(
            "exotune_devices_online",
            f"Devices seen within the last {int(self.online_window.total_seconds())} s "
            "(as the device list's 'online').",
        )
        devices.add_metric([], float(online))
        return [jobs, histogram, devices]


def _buckets(in_buckets: Sequence[Any], count: int) -> list[tuple[str, float]]:
    """Cumulative ``(le, count)`` pairs ending in ``+Inf``."""
    pairs = [
        (repr(bound), float(n or 0)) for bound, n in zip(JOB_BUCKETS_S, in_buckets, strict=True)
    ]
    return [*pairs, ("+Inf", float(count))]


def install_metrics_route(app: FastAPI, metrics: Metrics) -> None:
    """Serve ``GET /metrics`` (no login: keep it off the public network, docs/deployment.md)."""

    @app.get("/metrics", tags=["ops"], include_in_schema=False)
    def prometheus_metrics() -> Response:
        """Every metric in the Prometheus text format."""
        return Response(metrics.exposition(), media_type=CONTENT_TYPE_LATEST)
