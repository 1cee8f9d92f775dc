"""Engine and session factories for SQLite (embedded) and PostgreSQL."""

from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

from ..settings import Settings

log = logging.getLogger(__name__)


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    # WAL lets readers run during writes; synchronous=FULL makes an acknowledged
    # commit survive power loss (a device deletes what the server acknowledged).
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=FULL")
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute("PRAGMA busy_timeout=10000")
    cursor.close()


def _begin_before_savepoint(connection: Any, _name: str | None) -> None:
    # Python's sqlite3 begins a transaction only before INSERT/UPDATE/DELETE. A SAVEPOINT
    # outside one makes SQLite start a transaction that the savepoint's RELEASE then commits:
    # a label inserted in ``begin_nested()`` after the request's reads was committed on its
    # own, before the audit entry and history the same request writes next (which may then
    # fail on a busy database, leaving the label without them). Begin first, as DML would.
    dbapi_connection = connection.connection.dbapi_connection
    if not dbapi_connection.in_transaction:
        dbapi_connection.execute("BEGIN")


def begin_write(session: Session) -> bool:
    """On SQLite, take the database's write lock now (``BEGIN IMMEDIATE``); True if SQLite.

    For a decision that reads and then writes (an approval): the reads after this see the
    newest commit and no other writer can commit until this transaction ends. Python's
    sqlite3 begins a transaction only at the first write, so the reads before it would
    run outside one; a transaction that has written already holds the lock. PostgreSQL:
    False, nothing done (lock the rows instead, ``SELECT … FOR UPDATE``).
    """
    connection = session.connection()
    if connection.dialect.name != "sqlite":
        return False
    dbapi_connection = connection.connection.dbapi_connection
    if not dbapi_connection.in_transaction:  # type: ignore[union-attr]
        dbapi_connection.execute("BEGIN IMMEDIATE")  # type: ignore[union-attr]
    return True


def make_engine(settings: Settings) -> Engine:
    """Create the engine for the configured database (creating the data directory if needed)."""
    url = settings.effective_database_url
    if url.startswith("sqlite"):
        if settings.is_embedded:
            settings.data_dir.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url,
            connect_args={"check_same_thread": False},
            # The same pool bounds as PostgreSQL: the admission of API requests (admission.py)
            # is sized from them.
            pool_size=settings.db_pool_size,
            max_overflow=settings.db_max_overflow,
            pool_timeout=settings.db_pool_timeout_s,
        )
        event.listen(engine, "connect", _sqlite_pragmas)
        event.listen(engine, "savepoint", _begin_before_savepoint)
        return engine
    return create_engine(
        url,
        pool_size=settings.db_pool_size,
        max_overflow=settings.db_max_overflow,
        pool_timeout=settings.db_pool_timeout_s,
        pool_recycle=settings.db_pool_recycle_s or -1,
        pool_pre_ping=settings.db_pool_pre_ping,
    )


def embedded_write_problem(settings: Settings) -> str | None:
    """Why the embedded SQLite database cannot be written (read-only file or directory), or None.

    Checked before serving: SQLite would fail only at the first connection (its WAL files
    live next to the database) or, for a read-only file, at the first write.
    """
    if not settings.is_embedded:
        return None
    database = settings.data_dir / "exotune.db"
    for path in (database, settings.data_dir):
        if path.exists() and not os.access(path, os.W_OK):
            return (
                f"the database {database} cannot be written: {path} is read-only (a read-only "
                "file system, or permissions); make it writable and start again"
            )
    return None


def background_engine(settings: Settings, engine: Engine) -> Engine:
    """An engine of one connection for a background loop beside the app's ``engine``.

    Its queries never wait for a connection of the requests' pool (nor take one from a
    request), and they are not counted as the requests' (the API tests count queries per
    page). An in-memory SQLite database has one connection only: its engine is shared.
    """
    if engine.dialect.name == "sqlite" and engine.url.database in (None, "", ":memory:"):
        return engine
    own = make_engine(settings.model_copy(update={"db_pool_size": 1, "db_max_overflow": 0}))
    event.listen(engine, "engine_disposed", lambda _engine: own.dispose())
    return own


def session_factory(engine: Engine) -> sessionmaker[Session]:
    """Sessions that do not expire objects on commit (responses are built after commit)."""
    return sessionmaker(bind=engine, expire_on_commit=False)


_AFTER_COMMIT = "exotune.after_commit"


def after_commit(session: Session, action: Callable[..., object], *args: Any) -> None:
    """Have ``action(*args)`` run once ``session``'s transaction has committed.

    A request's session commits before the answer is sent (deps.get_session), and so do
    these actions: whoever got the answer of a change can rely on them having run (the
    device twin's notification, push/hub.py: the next poll of the device reads the change).
    Nothing runs if the transaction rolls back.
    """
    session.info.setdefault(_AFTER_COMMIT, []).append((action, args))


def run_after_commit(session: Session) -> None:
    """Run the actions :func:`after_commit` gave ``session`` (call right after its commit)."""
    for action, args in session.info.pop(_AFTER_COMMIT, ()):
        try:
            action(*args)
        except Exception:  # committed already: the answer stands; the failure is logged
            log.exception("an action after the commit failed: %r", action)


@contextmanager
def transaction(factory: sessionmaker[Session]) -> Iterator[Session]:
    """One unit of work: commit on success (then its after-commit actions), roll back on error."""
    session = factory()
    try:
        yield session
        session.commit()
        run_after_commit(session)
    except BaseException:
        session.rollback()
        raise
    finally:
        session.close()
