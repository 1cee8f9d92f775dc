"""Schema by migrations only; health and readiness; SQLite durability settings."""

from __future__ import annotations

import httpx
import pytest
from sqlalchemy import inspect, text

from exotune.server.app import create_app
from exotune.server.db.engine import make_engine
from exotune.server.db.migrate import current_revision, head_revision, upgrade
from exotune.server.settings import Settings

TABLES = {
    "users",
    "auth_tokens",
    "login_failures",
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
    "alembic_version",
}


def test_migrations_make_the_whole_schema(settings: Settings) -> None:
    engine = make_engine(settings)
    assert current_revision(engine) is None
    upgrade(engine)
    assert current_revision(engine) == head_revision() == "0004"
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
    assert response.json() == {"status": "ok", "schema": "0004", "schema_head": "0004"}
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
