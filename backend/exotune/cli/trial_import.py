"""``exotune import-trials``: a folder of recorded trials into a session (docs/import.md).

Like the other server commands it calls the services in one transaction on the
configured database (:func:`~exotune.cli.common.database`), never the HTTP API. All files
are read and checked first; anything wrong stores nothing and exits 1. ``--create-subject``
creates the subject in the same transaction, through the service of ``POST /subjects``
(its rules, its audit entry), only when every file is right. The server stack is
imported inside the functions that use it, so that the other commands start without it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from .common import (
    JsonOpt,
    UsageError,
    as_user,
    database,
    emit_json,
    new_subject,
    stderr,
    stdout,
    subject_code,
    user_errors,
)

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

    from ..core.recordings import ColumnMapping, ImportReport
    from ..server.db.models import SubjectRow, UserRow, VisitSessionRow
    from ..server.schemas.subjects import SubjectCreate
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
        str | None,
        typer.Option(
            "--leg",
            help="left, right, or unknown (a side not known: imported as the right leg).",
            show_default=False,
        ),
    ] = None,
    dry_run: Annotated[
        bool,
        typer.Option(
            "--dry-run", help="Only report what would be imported (the subject need not exist)."
        ),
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
    create_subject: Annotated[
        bool,
        typer.Option(
            "--create-subject",
            help="Create the subject (as POST /subjects: --as must be a clinician or admin).",
        ),
    ] = False,
    exo: Annotated[
        str | None,
        typer.Option(
            "--exo",
            help="With --create-subject: its exoskeleton (ewalk, autonomyo, other).",
            show_default=False,
        ),
    ] = None,
    weight_kg: Annotated[
        float | None,
        typer.Option(
            "--weight-kg",
            help="With --create-subject: body mass in kg (a GRF in %BW needs it).",
            show_default=False,
        ),
    ] = None,
    height_cm: Annotated[
        float | None,
        typer.Option(
            "--height-cm", help="With --create-subject: body height in cm.", show_default=False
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
        creating = _new_subject_of(
            subject, create=create_subject, exo=exo, weight_kg=weight_kg, height_cm=height_cm
        )
        mapping_text = mapping_file.read_text("utf-8") if mapping_file is not None else None
        with database() as sessions, transaction(sessions) as session:
            mapping = trial_import.resolve_mapping(
                mapping_text=mapping_text, preset=preset, allow_name_pattern=True
            )
            paths = _trial_paths(folder, mapping)
            target = _target(session, subject, creating, dry_run=dry_run, session_id=session_id)
            if creating is not None and as_email is not None:
                as_user(session, as_email, creating_subject=True)  # a dry run checks the role
            visit = _chosen_session(session, session_id, target)
            files = _uploads(folder, paths)
            report = trial_import.parse_files(
                files,
                mapping=mapping,
                leg=leg,
                subject=subject,
                exo_model=target.exo_model,
                body_mass_kg=target.weight_kg,
                subject_known=target.known,
            )
            digests = [trial_import.file_digest(f.data) for f in files]
            stored: list[dict[str, Any]] = []
            if report.ok and not dry_run:
                user = as_user(session, as_email or "", creating_subject=creating is not None)
                visit, stored = _store(
                    session,
                    files,
                    report,
                    digests,
                    subject=_stored_subject(session, target, user),
                    visit=visit,
                    user=user,
                )
            visit_id = visit.id if visit is not None else None
    answer = _Answer(
        report,
        dry_run,
        subject,
        visit_id,
        stored,
        digests,
        target.unchecked(mapping, leg),
        created=creating is not None and bool(stored),
    )
    if json_mode:
        emit_json(_json(answer))
    else:
        _print(answer)
    if not report.ok:
        raise typer.Exit(1)


def _check_options(folder: Path, *, leg: str | None, dry_run: bool, as_email: str | None) -> None:
    """Refuse a bad --leg, a folder that is none, and a real import without --as."""
    from ..core.recordings import MAPPING_LEGS  # the numeric stack: imported on use

    if leg is not None and leg not in MAPPING_LEGS:
        raise UsageError(f"--leg must be left, right or unknown, got {leg!r}")
    if not folder.is_dir():
        raise UsageError(f"{folder} is not a folder")
    if not dry_run and as_email is None:
        raise UsageError("give --as EMAIL: the user recorded as the importer")


def _new_subject_of(
    code: str,
    *,
    create: bool,
    exo: str | None,
    weight_kg: float | None,
    height_cm: float | None,
) -> SubjectCreate | None:
    """The subject --create-subject makes (validated as POST /subjects validates it)."""
    given = [
        name
        for name, value in (("--exo", exo), ("--weight-kg", weight_kg), ("--height-cm", height_cm))
        if value is not None
    ]
    if not create:
        if given:
            raise UsageError(
                f"{', '.join(given)} describe a subject to create: add --create-subject "
                "(an existing subject is changed with PATCH /api/v1/subjects/{id})"
            )
        return None
    if exo is None:
        raise UsageError("--create-subject needs --exo MODEL (ewalk, autonomyo or other)")
    return new_subject(code, exo_model=exo, weight_kg=weight_kg, height_cm=height_cm)


@dataclass(frozen=True, slots=True)
class _Target:
    """The subject imported into: stored (``row``), to be created (``new``), or neither
    (a dry run for a subject that does not exist: what needs it is not checked)."""

    code: str
    row: SubjectRow | None = None
    new: SubjectCreate | None = None

    @property
    def known(self) -> bool:
        return self.row is not None or self.new is not None

    @property
    def exo_model(self) -> str | None:
        facts = self.row or self.new
        return facts.exo_model if facts is not None else None

    @property
    def weight_kg(self) -> float | None:
        facts = self.row or self.new
        return facts.weight_kg if facts is not None else None

    def unchecked(self, mapping: ColumnMapping | None, leg: str | None) -> list[str]:
        """What a dry run for a subject that does not exist could not check."""
        if self.known:
            return []
        found = [
            f"subject {self.code} does not exist: the files' exoskeleton against the "
            "subject's (give --create-subject --exo MODEL to check it, or create the "
            "subject first)"
        ]
        if mapping is not None:
            try:
                load = mapping.grf[mapping.pick_leg(leg)]
            except (KeyError, ValueError):
                return found
            if load.unit == "%BW" and load.loaded_values is None:
                found.append(
                    "the GRF in %BW against the subject's body mass (add --weight-kg "
                    "with --create-subject); its shape was checked in %BW"
                )
        return found


def _target(
    session: Session,
    code: str,
    creating: SubjectCreate | None,
    *,
    dry_run: bool,
    session_id: int | None,
) -> _Target:
    """The subject of --subject: stored, to be created, or (dry run only) not there yet."""
    from sqlalchemy import select

    from ..server.db.models import SubjectRow

    found = session.scalar(select(SubjectRow).where(SubjectRow.code == code))
    if found is not None and creating is not None:
        raise UsageError(
            f"A subject with the code {code!r} already exists; drop --create-subject to "
            "import into it."
        )
    if found is None and creating is None and not dry_run:
        raise UsageError(
            f"--subject {code}: there is no subject with this code; create it with "
            "--create-subject --exo MODEL [--weight-kg KG], or check it first with --dry-run"
        )
    if found is None and session_id is not None:
        raise UsageError(f"--session {session_id}: subject {code} does not exist yet")
    return _Target(code, found, creating)


def _stored_subject(session: Session, target: _Target, user: UserRow) -> SubjectRow:
    """The subject's row: the stored one, or the one --create-subject creates now."""
    from ..server.services.subjects import create_subject

    if target.row is not None:
        return target.row
    assert target.new is not None  # _target: a real import has a subject or creates it
    return create_subject(session, subject_in=target.new, actor=user.email)


def _trial_paths(folder: Path, mapping: ColumnMapping | None) -> list[Path]:
    """The folder's trial files: exotune files, or those the mapping names (at most MAX_FILES)."""
    from ..core.recordings import find_files
    from ..server.services.trial_import import MAX_FILES

    patterns = EXOTUNE_FILES if mapping is None else (*mapping.files, "*.parquet")
    recursive = mapping is not None and mapping.recursive
    paths = find_files(folder, patterns, recursive=recursive)
    if not paths:
        raise UsageError(f"no files matching {', '.join(patterns)} in {folder}")
    if len(paths) > MAX_FILES:
        raise UsageError(f"{len(paths)} files in {folder}; at most {MAX_FILES} per import")
    return paths


def _chosen_session(
    session: Session, session_id: int | None, target: _Target
) -> VisitSessionRow | None:
    """The open session of --session (it must be the subject's), or None for a new one."""
    from ..server.db.models import VisitSessionRow
    from ..server.services.sessions import open_session

    if session_id is None or target.row is None:
        return None
    visit = session.get(VisitSessionRow, session_id)
    if visit is None or visit.subject_id != target.row.id:
        raise UsageError(f"--session {session_id}: no session of subject {target.code}")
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
    user: UserRow,
) -> tuple[VisitSessionRow, list[dict[str, Any]]]:
    """Store every parsed trial as the --as user, in the chosen session or a new one."""
    from ..server.schemas.trials import SessionCreate
    from ..server.services.sessions import create_session
    from ..server.services.trial_import import store_trial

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


@dataclass(frozen=True, slots=True)
class _Answer:
    """What the command prints: the report, and what it stored or could not check."""

    report: ImportReport
    dry_run: bool
    subject: str
    session_id: int | None
    stored: list[dict[str, Any]]
    digests: list[str]
    not_checked: list[str]
    created: bool = False


def _json(answer: _Answer) -> dict[str, Any]:
    from ..server.schemas.trial_import import TrialImportOut  # the API's answer, its file entries

    report = answer.report
    trial_ids: list[int | None] = [t["id"] for t in answer.stored] or [None] * len(answer.digests)
    out = TrialImportOut.build(
        report, [], dry_run=answer.dry_run, digests=answer.digests, trial_ids=trial_ids
    )
    return {
        "dry_run": answer.dry_run,
        "ok": report.ok,
        "subject": answer.subject,
        "subject_created": answer.created,
        "session_id": answer.session_id,
        "trials": answer.stored,
        "files": out.model_dump(mode="json")["files"],
        "warnings": sum(len(f.warnings) for f in report.files),
        "not_checked": answer.not_checked,
    }


_COLUMNS = (
    ("file", "left"),
    ("samples", "right"),
    ("rate (Hz)", "right"),
    ("jitter", "right"),
    ("resampled", "left"),
    ("labels", "right"),
    ("problems", "right"),
    ("warnings", "right"),
)


def _print(answer: _Answer) -> None:
    report = answer.report
    table = Table(
        title=f"Trial files for subject {escape(answer.subject)}" + (" (dry run)" * answer.dry_run)
    )
    for name, justify in _COLUMNS:
        # A long file name folds on a narrow terminal (it squeezed the figures out, no_wrap).
        table.add_column(name, justify=justify, overflow="fold")  # type: ignore[arg-type]
    for f in report.files:
        rate = f"{f.sample_rate_hz:.6g}" if f.sample_rate_hz is not None else "—"
        jitter = f"{f.jitter:.1%}" if f.jitter is not None else "—"
        problems = f"[red]{len(f.problems)}[/]" if f.problems else "0"
        warnings = f"[yellow]{len(f.warnings)}[/]" if f.warnings else "0"
        table.add_row(
            escape(f.name),
            str(f.samples),
            rate,
            jitter,
            "yes" if f.resampled else "no",
            str(f.labels),
            problems,
            warnings,
        )
    stdout.print(table)
    for problem in report.problems:
        stdout.print(escape(str(problem)), highlight=False, soft_wrap=True)
    for f in report.files:
        for warning in f.warnings:
            stdout.print(
                "[yellow]warning:[/] " + escape(str(warning)), highlight=False, soft_wrap=True
            )
    for item in answer.not_checked:
        stdout.print("not checked: " + escape(item), highlight=False, soft_wrap=True)
    _print_outcome(answer)


def _print_outcome(answer: _Answer) -> None:
    report = answer.report
    if not report.ok:
        count = len(report.problems)
        stderr.print(
            f"[bold red]error:[/] {count} problem{'s' * (count != 1)}; nothing was imported",
            highlight=False,
        )
    elif answer.dry_run:
        stdout.print(f"dry run: {len(report.files)} file(s) would be imported; nothing stored")
    else:
        if answer.created:
            stdout.print(f"created subject {escape(answer.subject)}", highlight=False)
        stdout.print(
            f"imported {len(answer.stored)} trial(s) into session {answer.session_id} of "
            f"subject {escape(answer.subject)} (file names are not stored; each trial's audit "
            "entry holds its file's SHA-256):",
            highlight=False,
        )
        for trial in answer.stored:
            stdout.print(
                f"  {escape(trial['name'])} → trial {trial['number']} (id {trial['id']}), "
                f"sha256 {trial['sha256']}",
                highlight=False,
                soft_wrap=True,
            )
