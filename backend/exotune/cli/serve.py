"""The server's processes: ``exotune serve`` (the web server) and ``exotune worker`` (Celery).

Settings come from ``EXOTUNE_*`` (docs/deployment.md). The server stack, uvicorn and celery
are imported inside the commands, so that the other commands start without them.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .common import UsageError, database, redacted, stdout, user_errors

if TYPE_CHECKING:
    from ..server.demo import DemoSeed
    from ..server.settings import Settings


def serve_cmd(
    host: Annotated[
        str | None, typer.Option("--host", help="Default: EXOTUNE_HOST or 127.0.0.1.")
    ] = None,
    port: Annotated[
        int | None, typer.Option("--port", help="Default: EXOTUNE_PORT or 8000.")
    ] = None,
    demo: Annotated[
        bool,
        typer.Option(
            "--demo",
            help="Seed an empty database once with simulated subjects, trials, labels and "
            "demo accounts (their passwords are printed).",
        ),
    ] = False,
) -> None:
    """Run the server (the embedded default upgrades its SQLite schema itself)."""
    import uvicorn

    from ..server.app import create_app
    from ..server.db.engine import embedded_write_problem
    from ..server.observability import configure_logging, uvicorn_log_options
    from ..server.settings import Settings

    with user_errors():
        settings = Settings()
        configure_logging(settings.log_format)  # json: before the app logs anything
        if (problem := embedded_write_problem(settings)) is not None:
            raise UsageError(problem)
        _require_free(host or settings.host, port or settings.port)
        if demo:
            _seed_demo(settings)
        application = create_app(settings)
        stdout.print(
            f"exotune serving on http://{host or settings.host}:{port or settings.port} "
            f"(database {redacted(settings.effective_database_url)})"
        )
    uvicorn.run(
        application,
        host=host or settings.host,
        port=port or settings.port,
        proxy_headers=False,  # forwarded headers only from EXOTUNE_TRUSTED_PROXIES (the app's)
        server_header=False,  # no "server: uvicorn" advertised
        **uvicorn_log_options(settings.log_format),
    )


def _require_free(host: str, port: int) -> None:
    """A usage error naming ``--port`` and ``EXOTUNE_PORT`` when the address is taken, before
    anything else is done (uvicorn would only print ``[Errno 98]`` after the start-up)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            probe.bind((host, port))
        except OSError as exc:
            if exc.errno not in (errno.EADDRINUSE, errno.EACCES):
                raise
            why = "is in use" if exc.errno == errno.EADDRINUSE else "is not allowed for you"
            raise UsageError(
                f"port {port} on {host} {why} (another exotune, or another program): choose "
                f"another one with --port (exotune serve --port {port + 1}) or EXOTUNE_PORT."
            ) from None


def _seed_demo(settings: Settings) -> None:
    """Seed the demo data (schema upgraded first) and print the demo accounts."""
    from ..server.demo import seed_demo

    with (
        _one_demo_at_a_time(settings.data_dir),
        database(settings) as sessions,
        stdout.status("seeding demo data (simulating subjects)…"),
    ):
        seed = seed_demo(settings, sessions)
    print_demo_seed(stdout, seed)


#: In the data directory: held by the ``--demo`` that upgrades the schema and seeds.
DEMO_LOCK_FILE = "demo-seed.lock"


@contextmanager
def _one_demo_at_a_time(data_dir: Path) -> Iterator[None]:
    """Wait for any other ``--demo`` on this data directory to finish upgrading and seeding.

    Two started at once on an empty directory would both upgrade the schema ("table
    audit_events already exists") or both seed ("a user … already exists"), and one would
    exit; after the wait the second finds the demo seeded earlier. The lock is the kernel's
    (flock): it goes with the process, so a killed --demo leaves no stale lock.
    """
    data_dir.mkdir(mode=0o700, parents=True, exist_ok=True)  # as the signing key's (private)
    with (data_dir / DEMO_LOCK_FILE).open("a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        yield


def print_demo_seed(console: Console, seed: DemoSeed) -> None:
    """What ``serve --demo`` seeded and the demo accounts to log in with."""
    console.print(seed.message, highlight=False)
    if not seed.accounts:
        return
    table = Table(title="Demo accounts (for the simulated demo data only)")
    table.add_column("role")
    table.add_column("email")
    table.add_column("password")
    for account in seed.accounts:
        table.add_row(account.role, account.email, escape(account.password))
    console.print(table)
    console.print(f"(also in {seed.accounts_file}, readable by you only)", highlight=False)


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
    from ..server.settings import Settings

    with user_errors():
        if pool not in ("prefork", "solo"):
            raise UsageError(f"--pool must be prefork or solo, not {pool!r}")
        if pool == "solo" and concurrency != 1:
            raise UsageError("--pool solo runs one job at once; leave --concurrency at 1")
        settings = Settings(job_backend="celery")  # the worker is the Celery backend
        try:  # celery is an extra
            from ..server.jobs.celery_app import make_celery
        except ImportError:
            raise UsageError(
                "exotune worker needs the celery extra: pip install 'exotune[celery]'"
            ) from None
        celery = make_celery(settings)
        if settings.log_format == "json":  # as `exotune serve` logs: one JSON object per line
            from celery.signals import setup_logging

            from ..server.observability import configure_logging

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
