"""Server administration: ``exotune db upgrade``, ``users …``, ``audit …``, ``server-key``.

They call the server's services in one transaction, like a request does, on the
configured database (``EXOTUNE_DATABASE_URL`` or the embedded SQLite in
``EXOTUNE_DATA_DIR``, whose schema they upgrade first as ``exotune serve`` does;
:func:`~exotune.cli.common.database`). The server stack is imported inside each command,
so that the other commands start without it.
"""

from __future__ import annotations

import getpass
import sys
from pathlib import Path
from typing import Annotated

import typer

from .common import UsageError, database, redacted, stdout, user_errors

db_app = typer.Typer(help="Database schema (Alembic migrations).")
users_app = typer.Typer(help="User accounts (observer < clinician < admin).", no_args_is_help=True)
audit_app = typer.Typer(help="The tamper-evident audit log.", no_args_is_help=True)


@db_app.command("upgrade")
def db_upgrade() -> None:
    """Bring the schema to the newest migration (EXOTUNE_DATABASE_URL or the embedded default)."""
    from ..server.db.engine import make_engine
    from ..server.db.migrate import current_revision, upgrade
    from ..server.settings import Settings

    with user_errors():
        settings = Settings()
        engine = make_engine(settings)
        upgrade(engine)
        stdout.print(
            f"database {redacted(settings.effective_database_url)} is at schema "
            f"{current_revision(engine)}"
        )
        engine.dispose()


def _read_password() -> str:
    """The password from stdin: prompted twice without echo on a terminal, else the first line."""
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
    from ..server.db.engine import transaction
    from ..server.services.users import create_user

    with user_errors():
        password = _read_password()
        with database() as sessions, transaction(sessions) as session:
            user = create_user(
                session, email=email, role=role.strip().lower(), password=password, actor="system"
            )
            summary = f"created {user.role} {user.email} (id {user.id})"
    stdout.print(summary, highlight=False)


def _temporary_password(email: str) -> str:
    """A random temporary password that passes the password rules (shown once)."""
    from ..server.services.passwords import random_password

    return random_password(email=email)


@users_app.command("reset-password")
def users_reset_password(
    email: Annotated[
        str, typer.Option("--email", help="The account's login email.", show_default=False)
    ],
    generate: Annotated[
        bool,
        typer.Option(
            "--generate",
            help="Make a random temporary password and print it once (else: read it from stdin).",
        ),
    ] = False,
) -> None:
    """Set a temporary password: the account's sessions end; it must be changed at next login."""
    from ..server.db.engine import transaction
    from ..server.services.password_changes import reset_password
    from ..server.services.users import get_by_email, normalize_email

    with user_errors():
        password = None if generate else _read_password()
        with database() as sessions, transaction(sessions) as session:
            address = normalize_email(email)
            user = get_by_email(session, address)
            if user is None:
                raise UsageError(f"there is no user with the email {address}")
            password = password or _temporary_password(address)
            user, ended = reset_password(
                session, user_id=user.id, password=password, actor="system"
            )
            summary = (
                f"reset the password of {user.role} {user.email} (id {user.id}); "
                f"{ended} session(s) ended; it must be changed at the next login"
            )
    stdout.print(summary, highlight=False, soft_wrap=True)
    if generate:
        stdout.print(f"temporary password: {password}", highlight=False, soft_wrap=True)


@audit_app.command("verify")
def audit_verify() -> None:
    """Walk the audit chain; exit 2 naming the first entry that does not match its hash."""
    from ..server.db.engine import transaction
    from ..server.services.audit import verify_chain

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


def server_key_cmd(
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Write the PEM here (else: print it).", show_default=False),
    ] = None,
) -> None:
    """The public key devices verify thresholds with (PEM): provision it with `--server-key`.

    Reads this server's signing key (``signing-key.pem`` in EXOTUNE_DATA_DIR or
    EXOTUNE_SIGNING_KEY_FILE), creating it as the server's first start would.
    """
    from ..server.services.signing import SigningKeyError, load_or_create
    from ..server.settings import Settings

    with user_errors():
        settings = Settings()
        try:
            key = load_or_create(settings.effective_signing_key_file)
        except SigningKeyError as exc:
            raise UsageError(f"cannot read the signing key: {exc}") from None
        pem = key.public_info()["pem"]
        if out is None:
            stdout.print(pem.rstrip("\n"), highlight=False, soft_wrap=True)
            return
        if out.exists():
            raise UsageError(f"{out} exists already; choose another --out")
        out.write_text(pem, encoding="ascii")
    stdout.print(f"wrote the server key {key.key_id} to {out}", highlight=False)
