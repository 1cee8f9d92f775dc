"""Alembic environment: the URL comes from exotune's Settings (or a shared connection)."""

from __future__ import annotations

from alembic import context
from sqlalchemy import Connection

from exotune.server.db import models  # noqa: F401  (registers the tables)
from exotune.server.db.base import Base
from exotune.server.db.engine import make_engine
from exotune.server.settings import Settings

config = context.config
target_metadata = Base.metadata


def run(connection: Connection) -> None:
    """Run the migrations on one connection, in one transaction."""
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


def main() -> None:
    """Use the connection exotune passed in, else connect with the environment's Settings."""
    connection = config.attributes.get("connection")
    if connection is not None:
        run(connection)
        return
    engine = make_engine(Settings())
    with engine.connect() as conn:
        run(conn)
    engine.dispose()


main()
