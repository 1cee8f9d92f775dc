"""``exotune export`` and ``exotune import``: one subject as a portable zip (docs/cli.md).

Like the other server commands they call the services in one transaction on the
configured database (``exotune.cli_server.database``), never the HTTP API.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


def export_cmd(
    subject: Annotated[
        str, typer.Option("--subject", help="The subject's code.", show_default=False)
    ],
    out: Annotated[Path, typer.Option("--out", help="The zip file to write.", show_default=False)],
) -> None:
    """Write one subject, its sessions, samples, labels, threshold sets, jobs and audit entries."""
    from .cli import UsageError, stdout, user_errors
    from .cli_server import database
    from .server.db.engine import transaction
    from .server.services.archive import export_subject

    with user_errors():
        if out.exists():
            raise UsageError(f"{out} exists already; choose another --out")
        with database() as sessions, transaction(sessions) as session:
            data = export_subject(session, code=subject)
        partial = out.with_name(out.name + ".partial")
        partial.write_bytes(data)
        partial.replace(out)
    stdout.print(f"exported subject {subject} to {out} ({len(data)} bytes)", highlight=False)


def import_cmd(
    file: Annotated[Path, typer.Argument(help="A zip written by `exotune export`.")],
    as_email: Annotated[
        str | None,
        typer.Option(
            "--as",
            help="An existing user to record as the creator of sessions whose creator "
            "has no account here (and as the actor of the audit entry).",
            show_default=False,
        ),
    ] = None,
) -> None:
    """Create the exported subject in this database, in one transaction (all or nothing)."""
    from .cli import UsageError, stdout, user_errors
    from .cli_server import database
    from .server.db.engine import transaction
    from .server.services.archive_import import import_subject
    from .server.services.users import get_by_email, normalize_email

    with user_errors():
        data = file.read_bytes()
        with database() as sessions, transaction(sessions) as session:
            user = None
            if as_email is not None:
                user = get_by_email(session, normalize_email(as_email))
                if user is None:
                    raise UsageError(f"--as {as_email}: there is no user with this email")
            result = import_subject(session, data=data, as_user=user)
    counts = ", ".join(f"{n} {name.replace('_', ' ')}" for name, n in result.counts.items())
    stdout.print(
        f"imported subject {result.code} (id {result.subject_id}): {counts}", highlight=False
    )
    if result.unmatched_users:
        stdout.print(
            "users without an account here (kept in the audit entry): "
            + ", ".join(result.unmatched_users),
            highlight=False,
        )
    if result.unmatched_devices:
        stdout.print(
            "devices not registered here (sessions without device; serials in the audit entry): "
            + ", ".join(result.unmatched_devices),
            highlight=False,
        )


def export_trials_cmd(
    subject: Annotated[
        str, typer.Option("--subject", help="The subject's code.", show_default=False)
    ],
    out: Annotated[
        Path, typer.Option("--out", help="The folder to write the files into.", show_default=False)
    ],
    file_format: Annotated[
        str, typer.Option("--format", help="csv (exotune trial CSV) or parquet.")
    ] = "csv",
) -> None:
    """Write every trial of a subject as one file each, <code>_<session>-<trial>.<format>."""
    from .cli import UsageError, stdout, user_errors
    from .cli_server import database
    from .server.db.engine import transaction
    from .server.services.trial_export import subject_trial_files

    with user_errors():
        if file_format not in ("csv", "parquet"):
            raise UsageError(f"--format must be csv or parquet, not {file_format!r}")
        if out.exists() and not out.is_dir():
            raise UsageError(f"--out {out} is a file; give a folder")
        with database() as sessions, transaction(sessions) as session:
            files = subject_trial_files(session, code=subject, file_format=file_format)
        taken = [f.filename for f in files if (out / f.filename).exists()]
        if taken:
            raise UsageError(
                f"{out / taken[0]} exists already ({len(taken)} of the {len(files)} files "
                "would be overwritten); choose another --out"
            )
        out.mkdir(parents=True, exist_ok=True)
        for file in files:
            partial = out / (file.filename + ".partial")
            partial.write_bytes(file.content)
            partial.replace(out / file.filename)
    stdout.print(
        f"exported {len(files)} trials of subject {subject} to {out} ({file_format})",
        highlight=False,
    )


def export_cohort_cmd(
    out: Annotated[Path, typer.Option("--out", help="The CSV file to write.", show_default=False)],
) -> None:
    """Write every subject × transition as one CSV: counts, thresholds, accuracies."""
    from .cli import UsageError, stdout, user_errors
    from .cli_server import database
    from .server.db.engine import transaction
    from .server.services.trial_export import cohort_csv

    with user_errors():
        if out.exists():
            raise UsageError(f"{out} exists already; choose another --out")
        with database() as sessions, transaction(sessions) as session:
            text = cohort_csv(session)
        partial = out.with_name(out.name + ".partial")
        partial.write_text(text, encoding="utf-8", newline="")
        partial.replace(out)
    rows = text.count("\n") - 1
    stdout.print(f"exported the cohort to {out} ({rows} rows)", highlight=False)
