"""Server administration commands: ``exotune users …``, ``exotune audit …``, ``exotune worker``.

They call the server's services in one transaction, like a request does, on the
configured database (``EXOTUNE_DATABASE_URL`` or the embedded SQLite in
``EXOTUNE_DATA_DIR``, whose schema they upgrade first as ``exotune serve`` does).
"""

from __future__ import annotations

import getpass
import logging
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from sqlalchemy.orm import Session, sessionmaker

    from .server.settings import Settings

users_app = typer.Typer(help="User accounts (observer < clinician < admin).", no_args_is_help=True)
audit_app = typer.Typer(help="The tamper-evident audit log.", no_args_is_help=True)


@contextmanager
def database(settings: Settings | None = None) -> Iterator[sessionmaker[Session]]:
    """Sessions on the configured database, its schema current; AppErrors become usage errors.

    The embedded SQLite database is upgraded first (as ``exotune serve`` does); another
    database must have been upgraded with ``exotune db upgrade``.
    """
    from sqlalchemy.exc import OperationalError

    from .cli import UsageError, _redacted
    from .server.db.engine import make_engine, session_factory
    from .server.db.migrate import is_current, upgrade
    from .server.errors import AppError
    from .server.settings import Settings

    settings = settings or Settings()
    engine = make_engine(settings)
    try:
        if settings.is_embedded:
            upgrade(engine)
        elif not is_current(engine):
            raise UsageError("the database schema is not current; run `exotune db upgrade` first")
        yield session_factory(engine)
    except OperationalError as exc:
        where = _redacted(settings.effective_database_url)
        raise UsageError(f"cannot use the database {where}: {exc.orig or exc}") from None
    except AppError as exc:
        raise UsageError(exc.message) from None
    finally:
        engine.dispose()


def _read_password() -> str:
    """The password from stdin: prompted twice without echo on a terminal, else the first line."""
    from .cli import UsageError

    if sys.stdin.isatty():
        password = getpass.getpass("Password: ")
        if getpass.getpass("Repeat the password: ") != password:
            raise UsageError("the two passwords differ")
        return password
    line = sys.stdin.readline()
    password = line.removesuffix("\n").removesuffix("\r")
    if not password:
        raise UsageError("no password on stdin (give it on the first line)")
    return password


@users_app.command("create")
def users_create(
    email: Annotated[str, typer.Option("--email", help="The login email.", show_default=False)],
    role: Annotated[
        str, typer.Option("--role", help="observer, clinician or admin.", show_default=False)
    ],
) -> None:
    """Create a user; the password is read from stdin (not echoed on a terminal)."""
    from .cli import stdout, user_errors
    from .server.db.engine import transaction
    from .server.services.users import create_user

    with user_errors():
        password = _read_password()
        with database() as sessions, transaction(sessions) as session:
            user = create_user(
                session, email=email, role=role.strip().lower(), password=password, actor="system"
            )
            summary = f"created {user.role} {user.email} (id {user.id})"
    stdout.print(summary, highlight=False)


@audit_app.command("verify")
def audit_verify() -> None:
    """Walk the audit chain; exit 2 naming the first entry that does not match its hash."""
    from .cli import UsageError, stdout, user_errors
    from .server.db.engine import transaction
    from .server.services.audit import verify_chain

    with user_errors():
        with database() as sessions, transaction(sessions) as session:
            report = verify_chain(session)
        if not report.ok:
            raise UsageError(
                f"audit chain broken at entry {report.broken_id}: {report.reason}; "
                f"the {report.entries} entries before it are intact"
            )
    stdout.print(f"chain intact: {report.entries} entries", highlight=False)
    stdout.print(f"head hash: {report.head_hash}", highlight=False)


def worker(
    concurrency: Annotated[
        int, typer.Option("--concurrency", min=1, help="Tuning jobs this worker runs at once.")
    ] = 1,
    pool: Annotated[
        str,
        typer.Option(
            "--pool",
            help="prefork (a process per job) or solo (jobs in this process, one at once).",
        ),
    ] = "prefork",
    loglevel: Annotated[str, typer.Option("--loglevel", help="Celery's log level.")] = "info",
) -> None:
    """Run a Celery worker for tuning jobs (settings from EXOTUNE_*: EXOTUNE_REDIS_URL …)."""
    import os

    from .cli import UsageError, stdout, user_errors
    from .server.settings import Settings

    with user_errors():
        if pool not in ("prefork", "solo"):
            raise UsageError(f"--pool must be prefork or solo, not {pool!r}")
        if pool == "solo" and concurrency != 1:
            raise UsageError("--pool solo runs one job at once; leave --concurrency at 1")
        settings = Settings(job_backend="celery")  # the worker is the Celery backend
        try:  # celery is an extra
            from .server.jobs.celery_app import make_celery
        except ImportError:
            raise UsageError(
                "exotune worker needs the celery extra: pip install 'exotune[celery]'"
            ) from None
        celery = make_celery(settings)
        if settings.log_format == "json":  # as `exotune serve` logs: one JSON object per line
            from celery.signals import setup_logging

            from .server.observability import configure_logging

            # A receiver of setup_logging keeps Celery from configuring logging itself.
            setup_logging.connect(
                lambda **_: configure_logging("json", level=_log_level(loglevel)), weak=False
            )
        stdout.print(
            f"exotune worker: queue {settings.celery_queue!r}, {pool} pool, "
            f"concurrency {concurrency}",
            highlight=False,
        )
    celery.worker_main(
        [
            "worker",
            f"--concurrency={concurrency}",
            f"--pool={pool}",
            f"--queues={settings.celery_queue}",
            f"--loglevel={loglevel}",
            f"--hostname=exotune-{os.getpid()}@%h",
            # Jobs need no worker-to-worker traffic; without it a worker is ready sooner.
            "--without-gossip",
            "--without-mingle",
            "--without-heartbeat",
        ]
    )


def _log_level(name: str) -> int:
    """The logging level named like Celery's --loglevel (info, WARNING …); INFO if unknown."""
    level = logging.getLevelName(name.upper())
    return level if isinstance(level, int) else logging.INFO
