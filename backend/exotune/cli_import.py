"""``exotune import-trials``: a folder of recorded trials into a session (docs/import.md).

Like the other server commands it calls the services in one transaction on the
configured database (``exotune.cli_server.database``), never the HTTP API. All files
are read and checked first; anything wrong stores nothing and exits 1.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

if TYPE_CHECKING:
    from .core.recordings import ImportReport

#: Files read without a mapping: exotune trial CSV and Parquet.
EXOTUNE_FILES = ("*.csv", "*.parquet")


def import_trials_cmd(
    folder: Annotated[
        Path, typer.Argument(help="The folder of recorded trial files.", show_default=False)
    ],
    subject: Annotated[
        str, typer.Option("--subject", help="The subject's code.", show_default=False)
    ],
    mapping_file: Annotated[
        Path | None,
        typer.Option("--mapping", help="A column mapping file (TOML or JSON).", show_default=False),
    ] = None,
    preset: Annotated[
        str | None,
        typer.Option("--preset", help="A mapping preset, e.g. exomove.", show_default=False),
    ] = None,
    leg: Annotated[
        str | None, typer.Option("--leg", help="left or right.", show_default=False)
    ] = None,
    dry_run: Annotated[
        bool, typer.Option("--dry-run", help="Only report what would be imported.")
    ] = False,
    session_id: Annotated[
        int | None,
        typer.Option(
            "--session",
            help="An open session of the subject (default: a new one).",
            show_default=False,
        ),
    ] = None,
    as_email: Annotated[
        str | None,
        typer.Option(
            "--as",
            help="The user recorded as the importer (needed unless --dry-run).",
            show_default=False,
        ),
    ] = None,
    json_mode: Annotated[
        bool, typer.Option("--json", help="Print one JSON document on stdout.")
    ] = False,
) -> None:
    """Import every trial file of a folder into a session of a subject, all or nothing."""
    from sqlalchemy import select

    from .cli import UsageError, emit_json, user_errors
    from .cli_server import database
    from .core.recordings import find_files
    from .server.db.engine import transaction
    from .server.db.models import SubjectRow, VisitSessionRow
    from .server.schemas.trials import SessionCreate
    from .server.services import trial_import
    from .server.services.sessions import create_session, open_session
    from .server.services.users import get_by_email, normalize_email

    with user_errors():
        if leg is not None and leg not in ("left", "right"):
            raise UsageError(f"--leg must be left or right, got {leg!r}")
        if not folder.is_dir():
            raise UsageError(f"{folder} is not a folder")
        if not dry_run and as_email is None:
            raise UsageError("give --as EMAIL: the user recorded as the importer")
        mapping_text = mapping_file.read_text("utf-8") if mapping_file is not None else None
        with database() as sessions, transaction(sessions) as session:
            mapping = trial_import.resolve_mapping(
                mapping_text=mapping_text, preset=preset, allow_name_pattern=True
            )
            patterns = EXOTUNE_FILES if mapping is None else (*mapping.files, "*.parquet")
            recursive = mapping is not None and mapping.recursive
            paths = find_files(folder, patterns, recursive=recursive)
            if not paths:
                raise UsageError(f"no files matching {', '.join(patterns)} in {folder}")
            if len(paths) > trial_import.MAX_FILES:
                raise UsageError(
                    f"{len(paths)} files in {folder}; at most {trial_import.MAX_FILES} per import"
                )
            found = session.scalar(select(SubjectRow).where(SubjectRow.code == subject))
            if found is None:
                raise UsageError(f"--subject {subject}: there is no subject with this code")
            visit = None
            if session_id is not None:
                visit = session.get(VisitSessionRow, session_id)
                if visit is None or visit.subject_id != found.id:
                    raise UsageError(f"--session {session_id}: no session of subject {subject}")
                visit = open_session(session, session_id=session_id)
            # name_pattern sees the folder's own path too (…/autonomyo/S03/trial.csv when
            # importing S03): files are named and shown by their relative path only (never
            # stored: a trial keeps its file's SHA-256 in its audit entry, not its name).
            root = folder.resolve().as_posix().rstrip("/")
            names = [p.relative_to(folder).as_posix() for p in paths]
            files = [
                trial_import.UploadedFile(name, p.read_bytes(), f"{root}/{name}")
                for name, p in zip(names, paths, strict=True)
            ]
            report = trial_import.parse_files(
                files, mapping=mapping, leg=leg, subject=subject, exo_model=found.exo_model
            )
            digests = [trial_import.file_digest(f.data) for f in files]
            stored: list[dict[str, Any]] = []
            if report.ok and not dry_run:
                user = get_by_email(session, normalize_email(as_email or ""))
                if user is None:
                    raise UsageError(f"--as {as_email}: there is no user with this email")
                if visit is None:
                    visit = create_session(
                        session,
                        session_in=SessionCreate(subject_id=found.id),
                        user_id=user.id,
                        actor=user.email,
                    )
                for upload, result, digest in zip(files, report.files, digests, strict=True):
                    assert result.trial is not None  # report.ok
                    trial = trial_import.store_trial(
                        session,
                        visit=visit,
                        parsed=result.trial,
                        file_sha256=digest,
                        file_bytes=len(upload.data),
                        user_id=user.id,
                        actor=user.email,
                    )
                    stored.append(
                        {
                            "id": trial.id,
                            "number": trial.number,
                            "name": result.name,
                            "sha256": digest,
                        }
                    )
            visit_id = visit.id if visit is not None else None
    if json_mode:
        emit_json(
            _json(
                report,
                dry_run=dry_run,
                subject=subject,
                session_id=visit_id,
                stored=stored,
                digests=digests,
            )
        )
    else:
        _print(report, dry_run=dry_run, subject=subject, session_id=visit_id, stored=stored)
    if not report.ok:
        raise typer.Exit(1)


def _json(
    report: ImportReport,
    *,
    dry_run: bool,
    subject: str,
    session_id: int | None,
    stored: list[dict[str, Any]],
    digests: list[str],
) -> dict[str, Any]:
    from .server.schemas.trial_import import TrialImportOut  # the API's answer, its file entries

    trial_ids: list[int | None] = [t["id"] for t in stored] or [None] * len(digests)
    answer = TrialImportOut.build(report, [], dry_run=dry_run, digests=digests, trial_ids=trial_ids)
    return {
        "dry_run": dry_run,
        "ok": report.ok,
        "subject": subject,
        "session_id": session_id,
        "trials": stored,
        "files": answer.model_dump(mode="json")["files"],
    }


def _print(
    report: ImportReport,
    *,
    dry_run: bool,
    subject: str,
    session_id: int | None,
    stored: list[dict[str, Any]],
) -> None:
    from rich.markup import escape
    from rich.table import Table

    from .cli import stderr, stdout

    table = Table(title=f"Trial files for subject {escape(subject)}" + (" (dry run)" * dry_run))
    for name, justify in (
        ("file", "left"),
        ("samples", "right"),
        ("rate (Hz)", "right"),
        ("jitter", "right"),
        ("resampled", "left"),
        ("labels", "right"),
        ("problems", "right"),
    ):
        table.add_column(name, justify=justify, no_wrap=name == "file")  # type: ignore[arg-type]
    for f in report.files:
        rate = f"{f.sample_rate_hz:.6g}" if f.sample_rate_hz is not None else "—"
        jitter = f"{f.jitter:.1%}" if f.jitter is not None else "—"
        problems = f"[red]{len(f.problems)}[/]" if f.problems else "0"
        table.add_row(
            escape(f.name),
            str(f.samples),
            rate,
            jitter,
            "yes" if f.resampled else "no",
            str(f.labels),
            problems,
        )
    stdout.print(table)
    for problem in report.problems:
        stdout.print(escape(str(problem)), highlight=False, soft_wrap=True)
    if not report.ok:
        count = len(report.problems)
        stderr.print(
            f"[bold red]error:[/] {count} problem{'s' * (count != 1)}; nothing was imported",
            highlight=False,
        )
    elif dry_run:
        stdout.print(f"dry run: {len(report.files)} file(s) would be imported; nothing stored")
    else:
        stdout.print(
            f"imported {len(stored)} trial(s) into session {session_id} of subject "
            f"{escape(subject)} (file names are not stored; each trial's audit entry holds "
            "its file's SHA-256):",
            highlight=False,
        )
        for trial in stored:
            stdout.print(
                f"  {escape(trial['name'])} → trial {trial['number']} (id {trial['id']}), "
                f"sha256 {trial['sha256']}",
                highlight=False,
                soft_wrap=True,
            )
