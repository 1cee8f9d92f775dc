"""API tests run against real databases: SQLite always, PostgreSQL when it is reachable.

PostgreSQL is required (not skipped) when EXOTUNE_REQUIRE_POSTGRES=1, which .ci/run sets.
Each test session gets its own PostgreSQL database, created and dropped here; under
pytest-xdist every worker is a session of its own, so every worker has its own database.
Likewise Redis (for the Celery and fan-out tests) with EXOTUNE_REQUIRE_REDIS=1: a database
number per session, and under xdist one per worker (``redis_url``).
"""

from __future__ import annotations

import asyncio
import os
import random
import shutil
import socket
import uuid
import zlib
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import pytest
import redis
from sqlalchemy import create_engine, text
from sqlalchemy.engine import make_url

from exotune.server.db.migrate import upgrade
from exotune.server.settings import Settings

from .helpers import Api, serving

POSTGRES_ADMIN_URL = os.environ.get(
    "EXOTUNE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test"
)
REQUIRE_POSTGRES = os.environ.get("EXOTUNE_REQUIRE_POSTGRES") == "1"
# Given, it is used as it is (by every xdist worker); else 127.0.0.1:6379 (``redis_url``).
REDIS_URL = os.environ.get("EXOTUNE_TEST_REDIS_URL")
REDIS_DATABASES = 15  # numbers 1..15; 0 is left to whatever else uses this Redis
REQUIRE_REDIS = os.environ.get("EXOTUNE_REQUIRE_REDIS") == "1"
MQTT_HOST, MQTT_PORT = "127.0.0.1", 1883
REQUIRE_MQTT = os.environ.get("EXOTUNE_REQUIRE_MQTT") == "1"


def _postgres_reachable() -> str | None:
    try:
        engine = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT")
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        engine.dispose()
    except Exception as exc:  # the reason goes into the skip message
        return f"{exc.__class__.__name__}: {str(exc).splitlines()[0]}"
    return None


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """URL of a fresh PostgreSQL database for this test session."""
    problem = _postgres_reachable()
    if problem is not None:
        message = f"PostgreSQL at {POSTGRES_ADMIN_URL} is not reachable ({problem})"
        if REQUIRE_POSTGRES:
            pytest.fail(message + " and EXOTUNE_REQUIRE_POSTGRES=1")
        pytest.skip(message)
    name = f"exotune_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(POSTGRES_ADMIN_URL).set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def empty_postgres(url: str) -> str:
    """Drop every table of the test session's PostgreSQL database; returns ``url``."""
    engine = create_engine(url)
    with engine.begin() as conn:
        conn.execute(text("DROP SCHEMA public CASCADE"))
        conn.execute(text("CREATE SCHEMA public"))
    engine.dispose()
    return url


@pytest.fixture(params=["sqlite", "postgresql"])
def settings(request: pytest.FixtureRequest, tmp_path: Path) -> Settings:
    """Server settings for one backend; the PostgreSQL database is emptied per test."""
    if request.param == "sqlite":
        return Settings(data_dir=tmp_path / "data")
    url = empty_postgres(request.getfixturevalue("postgres_url"))
    return Settings(data_dir=tmp_path / "data", database_url=url)


def redis_database(config: pytest.Config) -> int:
    """This session's Redis database number (1..15).

    The fan-out channels carry the number, so test runs on one Redis (whose trial ids all
    start at 1) stay apart; so do the Celery workers' broadcasts. A run without xdist draws
    one; the workers of an xdist run take consecutive numbers from an offset drawn from the
    run's id, so no two workers of a run share one (at most 15 workers).
    """
    workerinput = getattr(config, "workerinput", None)
    if workerinput is None:
        return random.randrange(1, REDIS_DATABASES + 1)
    count, index = int(workerinput["workercount"]), int(workerinput["workerid"].removeprefix("gw"))
    if count > REDIS_DATABASES:
        pytest.fail(f"{count} xdist workers, but only {REDIS_DATABASES} Redis databases to give")
    offset = zlib.crc32(str(workerinput["testrunuid"]).encode())
    return 1 + (offset + index) % REDIS_DATABASES


@pytest.fixture(scope="session")
def redis_url(pytestconfig: pytest.Config) -> str:
    """The test Redis, or a skip (a failure with EXOTUNE_REQUIRE_REDIS=1)."""
    url = REDIS_URL or f"redis://127.0.0.1:6379/{redis_database(pytestconfig)}"
    try:
        with redis.Redis.from_url(url, socket_connect_timeout=2) as client:
            client.ping()
    except (redis.RedisError, OSError) as exc:
        message = f"Redis at {url} is not reachable ({exc.__class__.__name__}: {exc})"
        if REQUIRE_REDIS:
            pytest.fail(message + " and EXOTUNE_REQUIRE_REDIS=1")
        pytest.skip(message)
    return url


@pytest.fixture
def anyio_backend() -> str:
    """Run async tests on asyncio only."""
    return "asyncio"


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An SQLite database file migrated to the newest schema once per test session."""
    path = tmp_path_factory.mktemp("schema") / "exotune.db"
    engine = create_engine(f"sqlite:///{path}")
    upgrade(engine)
    engine.dispose()
    return path


@pytest.fixture(scope="session")
def postgres_template(postgres_url: str) -> Iterator[str]:
    """A PostgreSQL database migrated to the newest schema once per test session (its name)."""
    name = f"exotune_template_{uuid.uuid4().hex[:12]}"
    admin = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'CREATE DATABASE "{name}"'))
    engine = create_engine(make_url(postgres_url).set(database=name))
    upgrade(engine)
    engine.dispose()  # a template database must have no connections when it is copied
    try:
        yield name
    finally:
        with admin.connect() as conn:
            conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


def with_schema(request: pytest.FixtureRequest, settings: Settings) -> Settings:
    """``settings``' (empty) database given the newest schema by copying a migrated template.

    Migrating a database costs about 0.4 s; copying the template about 0.05 s (a file copy,
    or PostgreSQL's ``CREATE DATABASE … TEMPLATE``, which copies the migrated one). The app
    starting on it finds it at the newest revision and migrates nothing. The migrations
    themselves are tested where they run (tests/api/test_migrations.py, test_ops.py).
    """
    if settings.is_embedded:
        target = settings.data_dir / "exotune.db"
        assert settings.effective_database_url == f"sqlite:///{target}"
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(request.getfixturevalue("sqlite_template"), target)
        return settings
    template = request.getfixturevalue("postgres_template")
    database = make_url(settings.database_url).database
    admin = create_engine(POSTGRES_ADMIN_URL, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        conn.execute(text(f'DROP DATABASE IF EXISTS "{database}" WITH (FORCE)'))
        conn.execute(text(f'CREATE DATABASE "{database}" TEMPLATE "{template}"'))
    admin.dispose()
    return settings


@pytest.fixture
async def api(request: pytest.FixtureRequest, settings: Settings) -> AsyncIterator[Api]:
    """The app on this test's database (the newest schema), with an httpx client."""
    async with serving(with_schema(request, settings)) as running:
        yield running


def _broker_problem() -> str | None:
    try:
        with socket.create_connection((MQTT_HOST, MQTT_PORT), timeout=1):
            return None
    except OSError as exc:
        return f"{exc.__class__.__name__}: {exc}"


@pytest.fixture
def broker() -> str:
    """The URL of the real MQTT broker (skip, or fail under EXOTUNE_REQUIRE_MQTT=1, if down)."""
    problem = _broker_problem()
    if problem is not None:
        message = f"no MQTT broker at {MQTT_HOST}:{MQTT_PORT} ({problem})"
        if REQUIRE_MQTT:
            pytest.fail(message + " and EXOTUNE_REQUIRE_MQTT=1")
        pytest.skip(message)
    return f"mqtt://{MQTT_HOST}:{MQTT_PORT}"


@pytest.fixture
async def mqtt_api(settings: Settings, broker: str) -> AsyncIterator[Api]:
    """The app with chunks over MQTT on (a share group of its own), its subscription in place."""
    configured = settings.model_copy(
        update={
            "mqtt_url": broker,
            "mqtt_accept_chunks": True,
            "mqtt_share_group": f"test-{uuid.uuid4().hex[:12]}",
        }
    )
    async with serving(configured) as api:
        ingest = api.app.state.mqtt_chunks
        assert await asyncio.to_thread(ingest.subscribed.wait, 10), "not subscribed"
        yield api
