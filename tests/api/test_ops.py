"""Schema by migrations only; health and readiness; SQLite durability settings."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import anyio
import httpx
import pytest
from fastapi import FastAPI
from sqlalchemy import inspect, text
from sqlalchemy.exc import TimeoutError as SQLAlchemyTimeoutError

from exotune.server.app import create_app
from exotune.server.db.engine import make_engine
from exotune.server.db.migrate import current_revision, head_revision, upgrade
from exotune.server.settings import Settings

TABLES = {
    "users",
    "auth_tokens",
    "login_failures",
    "login_refusals",
    "subjects",
    "devices",
    "sessions",
    "trials",
    "sample_chunks",
    "labels",
    "label_edits",
    "threshold_sets",
    "tuning_jobs",
    "bo_observations",
    "audit_events",
    "personalization_runs",
    "personalization_steps",
    "shadow_scores",
    "exploration_grants",
    "alembic_version",
}


def test_migrations_make_the_whole_schema(settings: Settings) -> None:
    engine = make_engine(settings)
    assert current_revision(engine) is None
    upgrade(engine)
    assert current_revision(engine) == head_revision() == "0014"
    assert set(inspect(engine).get_table_names()) == TABLES
    upgrade(engine)  # idempotent
    engine.dispose()


async def _get(settings: Settings, path: str, *, migrate: bool) -> httpx.Response:
    app = create_app(settings, migrate=migrate)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
            return await client.get(path)


@pytest.mark.anyio
async def test_ready_only_with_a_current_schema(settings: Settings) -> None:
    response = await _get(settings, "/readyz", migrate=False)
    assert response.status_code == 503
    assert "exotune db upgrade" in response.json()["detail"]
    response = await _get(settings, "/readyz", migrate=True)
    assert response.status_code == 200
    assert response.json() == {"status": "ok", "schema": "0014", "schema_head": "0014"}
    assert (await _get(settings, "/healthz", migrate=False)).json() == {"status": "ok"}


@pytest.mark.anyio
async def test_unreachable_database_is_not_ready(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = Settings(data_dir=tmp_path, database_url="postgresql://nobody@127.0.0.1:1/none")
    response = await _get(bad, "/readyz", migrate=False)
    assert response.status_code == 503
    assert response.json()["detail"].startswith("database unreachable")


def test_embedded_sqlite_is_durable_wal(tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = Settings(data_dir=tmp_path / "d")
    assert settings.is_embedded
    engine = make_engine(settings)
    with engine.connect() as conn:
        assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
        assert conn.execute(text("PRAGMA synchronous")).scalar() == 2  # FULL
        assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
    assert (tmp_path / "d" / "exotune.db").exists()
    engine.dispose()


def test_settings_refuse_unknown_databases(tmp_path) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="sqlite:// or postgresql://"):
        Settings(data_dir=tmp_path, database_url="mysql://x")
    s = Settings(data_dir=tmp_path, database_url="postgresql://u@h/db")
    assert s.effective_database_url == "postgresql+psycopg://u@h/db"


def test_postgres_pool_follows_the_settings(postgres_url: str, tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = Settings(
        data_dir=tmp_path,
        database_url=postgres_url,
        db_pool_size=2,
        db_max_overflow=0,
        db_pool_timeout_s=0.5,
        db_pool_recycle_s=0,
    )
    engine = make_engine(settings)
    try:
        held = [engine.connect(), engine.connect()]
        with pytest.raises(SQLAlchemyTimeoutError):  # the third waits 0.5 s, then fails
            engine.connect()
        pids = [c.execute(text("SELECT pg_backend_pid()")).scalar() for c in held]
        for connection in held:
            connection.close()  # back to the pool, still open
        # PostgreSQL drops them (a restart, a failover): the pre-ping replaces them unseen.
        with make_engine(Settings(data_dir=tmp_path, database_url=postgres_url)).connect() as c:
            for pid in pids:
                c.execute(text("SELECT pg_terminate_backend(:pid)"), {"pid": pid})
        with engine.connect() as connection:
            assert connection.execute(text("SELECT 1")).scalar() == 1
            assert connection.execute(text("SELECT pg_backend_pid()")).scalar() not in pids
    finally:
        engine.dispose()


@pytest.mark.anyio
async def test_readyz_covers_the_celery_broker(tmp_path) -> None:  # type: ignore[no-untyped-def]
    settings = Settings(
        data_dir=tmp_path, job_backend="celery", celery_broker_url="redis://127.0.0.1:1/0"
    )
    response = await _get(settings, "/readyz", migrate=True)
    assert response.status_code == 503
    assert response.json()["detail"] == "the Celery broker is unreachable (OperationalError)."


async def _ready_until(app: FastAPI, mqtt: str, timeout_s: float = 15.0) -> dict[str, Any]:
    """/readyz's body once it reports the MQTT broker as ``mqtt`` (the client connects late)."""
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://test") as client:
        for _ in range(int(timeout_s / 0.1)):
            response = await client.get("/readyz")
            assert response.status_code == 200, response.text  # never out of service for it
            body: dict[str, Any] = response.json()
            if body.get("mqtt") == mqtt:
                return body
            await anyio.sleep(0.1)
    raise AssertionError(f"/readyz never reported mqtt={mqtt}: {body}")


@pytest.mark.anyio
async def test_readyz_reports_the_mqtt_broker_without_leaving_service(
    broker: str, tmp_path: Path
) -> None:
    up = create_app(Settings(data_dir=tmp_path / "up", mqtt_url=broker))
    async with up.router.lifespan_context(up):
        body = await _ready_until(up, "connected")
        assert body["status"] == "ok"
    down = create_app(Settings(data_dir=tmp_path / "down", mqtt_url="mqtt://127.0.0.1:1"))
    async with down.router.lifespan_context(down):
        body = await _ready_until(down, "disconnected")
        assert body["status"] == "degraded"
        assert "devices receive their thresholds by long-polling" in body["detail"]
        assert "mqtt://127.0.0.1:1" in body["detail"]
