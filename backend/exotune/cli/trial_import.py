"""``exotune import-trials``: a folder of recorded trials into a session (docs/import.md).

Like the other server commands it calls the services in one transaction on the
configured database (:func:`~exotune.cli.common.database`), never the HTTP API. All files
are read and checked first; anything wrong stores nothing and exits 1. The server stack is
imported inside the functions that use it, so that the other commands start without it.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from ..core.recordings import ColumnMapping, ImportReport, find_files
from .common import (
    JsonOpt,
    UsageError,
    database,
    emit_json,
    stderr,
    stdout,
    subject_code,
    user_errors,
)

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

    from ..server.db.models import SubjectRow, VisitSessionRow
    from ..server.services.trial_import import UploadedFile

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
    json_mode: JsonOpt = False,
) -> None:
    """Import every trial file of a folder into a session of a subject, all or nothing."""
    from ..server.db.engine import transaction
    from ..server.services import trial_import

    with user_errors():
        subject_code(subject)
        _check_options(folder, leg=leg, dry_run=dry_run, as_email=as_email)
        mapping_text = mapping_file.read_text("utf-8") if mapping_file is not None else None
        with database() as sessions, transaction(sessions) as session:
            mapping = trial_import.resolve_mapping(
                mapping_text=mapping_text, preset=preset, allow_name_pattern=True
            )
            paths = _trial_paths(folder, mapping)
            found = _subject(session, subject)
            visit = _chosen_session(session, session_id, subject=found, code=subject)
            files = _uploads(folder, paths)
            report = trial_import.parse_files(
                files, mapping=mapping, leg=leg, subject=subject, exo_model=found.exo_model
            )
            digests = [trial_import.file_digest(f.data) for f in files]
            stored: list[dict[str, Any]] = []
            if report.ok and not dry_run:
                visit, stored = _store(
                    session, files, report, digests, subject=found, visit=visit, as_email=as_email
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


def _check_options(folder: Path, *, leg: str | None, dry_run: bool, as_email: str | None) -> None:
    """Refuse a bad --leg, a folder that is none, and a real import without --as."""
    if leg is not None and leg not in ("left", "right"):
        raise UsageError(f"--leg must be left or right, got {leg!r}")
    if not folder.is_dir():
        raise UsageError(f"{folder} is not a folder")
    if not dry_run and as_email is None:
        raise UsageError("give --as EMAIL: the user recorded as the importer")


def _trial_paths(folder: Path, mapping: ColumnMapping | None) -> list[Path]:
    """The folder's trial files: exotune files, or those the mapping names (at most MAX_FILES)."""
    from ..server.services.trial_import import MAX_FILES

    patterns = EXOTUNE_FILES if mapping is None else (*mapping.files, "*.parquet")
    recursive = mapping is not None and mapping.recursive
    paths = find_files(folder, patterns, recursive=recursive)
    if not paths:
        raise UsageError(f"no files matching {', '.join(patterns)} in {folder}")
    if len(paths) > MAX_FILES:
        raise UsageError(f"{len(paths)} files in {folder}; at most {MAX_FILES} per import")
    return paths


def _subject(session: Session, code: str) -> SubjectRow:
    """The subject of --subject."""
    from sqlalchemy import select

    from ..server.db.models import SubjectRow

    found = session.scalar(select(SubjectRow).where(SubjectRow.code == code))
    if found is None:
        raise UsageError(f"--subject {code}: there is no subject with this code")
    return found


def _chosen_session(
    session: Session, session_id: int | None, *, subject: SubjectRow, code: str
) -> VisitSessionRow | None:
    """The open session of --session (it must be the subject's), or None for a new one."""
    from ..server.db.models import VisitSessionRow
    from ..server.services.sessions import open_session

    if session_id is None:
        return None
    visit = session.get(VisitSessionRow, session_id)
    if visit is None or visit.subject_id != subject.id:
        raise UsageError(f"--session {session_id}: no session of subject {code}")
    return open_session(session, session_id=session_id)


def _uploads(folder: Path, paths: list[Path]) -> list[UploadedFile]:
    """Each file's bytes, named by its path relative to the folder."""
    from ..server.services.trial_import import UploadedFile

    # name_pattern sees the folder's own path too (…/autonomyo/S03/trial.csv when
    # importing S03): files are named and shown by their relative path only (never
    # stored: a trial keeps its file's SHA-256 in its audit entry, not its name).
    root = folder.resolve().as_posix().rstrip("/")
    names = [p.relative_to(folder).as_posix() for p in paths]
    return [
        UploadedFile(name, p.read_bytes(), f"{root}/{name}")
        for name, p in zip(names, paths, strict=True)
    ]


def _store(
    session: Session,
    files: list[UploadedFile],
    report: ImportReport,
    digests: list[str],
    *,
    subject: SubjectRow,
    visit: VisitSessionRow | None,
    as_email: str | None,
) -> tuple[VisitSessionRow, list[dict[str, Any]]]:
    """Store every parsed trial as the --as user, in the chosen session or a new one."""
    from ..server.schemas.trials import SessionCreate
    from ..server.services.sessions import create_session
    from ..server.services.trial_import import store_trial
    from ..server.services.users import get_by_email, normalize_email

    user = get_by_email(session, normalize_email(as_email or ""))
    if user is None:
        raise UsageError(f"--as {as_email}: there is no user with this email")
    if visit is None:
        visit = create_session(
            session,
            session_in=SessionCreate(subject_id=subject.id),
            user_id=user.id,
            actor=user.email,
        )
    stored: list[dict[str, Any]] = []
    for upload, result, digest in zip(files, report.files, digests, strict=True):
        assert result.trial is not None  # report.ok
        trial = store_trial(
            session,
            visit=visit,
            parsed=result.trial,
            file_sha256=digest,
            file_bytes=len(upload.data),
            user_id=user.id,
            actor=user.email,
        )
        stored.append(
            {"id": trial.id, "number": trial.number, "name": result.name, "sha256": digest}
        )
    return visit, stored


def _json(
    report: ImportReport,
    *,
    dry_run: bool,
    subject: str,
    session_id: int | None,
    stored: list[dict[str, Any]],
    digests: list[str],
) -> dict[str, Any]:
    from ..server.schemas.trial_import import TrialImportOut  # the API's answer, its file entries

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
