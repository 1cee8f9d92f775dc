"""Alembic migrations are the only way the schema is made (``exotune db upgrade``)."""

from __future__ import annotations

from functools import cache
from importlib import resources

from alembic import command
from alembic.config import Config
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, column, inspect, select, table

VERSION_TABLE = "alembic_version"


def alembic_config() -> Config:
    """Alembic configuration pointing at the packaged migrations (works from a wheel too)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(resources.files("exotune.migrations")))
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Bring the database schema to ``revision`` (default: the newest).

    A database already at the newest revision is left as it is without starting alembic's
    machinery (a server start, and every test's app, ask this of a migrated database).
    """
    if revision == "head" and is_current(engine):
        return
    cfg = alembic_config()
    with engine.begin() as connection:
        cfg.attributes["connection"] = connection
        command.upgrade(cfg, revision)


@cache  # the shipped migrations do not change while the process runs (/readyz asks often)
def head_revision() -> str | None:
    """The newest migration shipped with this version of exotune."""
    return ScriptDirectory.from_config(alembic_config()).get_current_head()


def current_revision(engine: Engine) -> str | None:
    """The migration the database is at (None for an empty database).

    Read from alembic's version table directly: a MigrationContext logs two INFO lines each
    time, and ``/readyz`` asks on every health check.
    """
    with engine.connect() as connection:
        if not inspect(connection).has_table(VERSION_TABLE):
            return None
        return connection.execute(
            select(column("version_num")).select_from(table(VERSION_TABLE))
        ).scalar()


def is_current(engine: Engine) -> bool:
    """True when the database schema is at the newest migration."""
    return current_revision(engine) == head_revision()
