"""``exotune export-trials`` and ``exotune export-cohort``: a subject's trial files, the cohort CSV.

``export-trials`` writes one file per trial (exotune trial CSV or Parquet, docs/export.md);
``export-cohort`` one CSV row per subject × transition. Like the other server commands they
call the services in one transaction on the configured database
(:func:`~exotune.cli.common.database`), never the HTTP API; the server stack is imported
inside each command, so that the other commands start without it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import UsageError, database, stdout, subject_code, user_errors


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
    from ..server.db.engine import transaction
    from ..server.services.trial_export import subject_trial_files

    with user_errors():
        subject_code(subject)
        if file_format not in ("csv", "parquet"):
            raise UsageError(f"--format must be csv or parquet, not {file_format!r}")
        if out.exists() and not out.is_dir():
            raise UsageError(f"--out {out} is a file; give a folder")
        with database() as sessions, transaction(sessions) as session:
            files = subject_trial_files(session, code=subject, file_format=file_format)
        for file in files:
            _inside(out, file.filename)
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


def _inside(folder: Path, name: str) -> None:
    """Refuse a file name that would leave ``folder`` (a code cannot make one; this checks)."""
    root = folder.resolve()
    if (root / name).resolve().parent != root:
        raise UsageError(f"the file name {name!r} would leave --out {folder}; nothing written")


def export_cohort_cmd(
    out: Annotated[Path, typer.Option("--out", help="The CSV file to write.", show_default=False)],
) -> None:
    """Write every subject × transition as one CSV: counts, thresholds, accuracies."""
    from ..server.db.engine import transaction
    from ..server.services.trial_export import cohort_csv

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
