"""``exotune report``: one subject's clinical report as PDF or HTML (docs/report.md).

Like the other server commands it calls the services in one transaction on the configured
database (:func:`~exotune.cli.common.database`), never the HTTP API. The server stack is
imported inside the command, so that the other commands start without it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .common import UsageError, database, stdout, user_errors


def report_cmd(
    subject: Annotated[
        str, typer.Option("--subject", help="The subject's code.", show_default=False)
    ],
    out: Annotated[
        Path,
        typer.Option("--out", help="The file to write: FILE.pdf or FILE.html.", show_default=False),
    ],
) -> None:
    """Write the subject's report: sessions, accuracy, threshold history, cycles, tuning."""
    from sqlalchemy import select

    from ..server.db.engine import transaction
    from ..server.db.models import SubjectRow
    from ..server.errors import AppError
    from ..server.report.build import build_report
    from ..server.report.pdf import find_chromium, html_to_pdf
    from ..server.settings import Settings

    kind = out.suffix.lower()
    with user_errors():
        if kind not in (".pdf", ".html"):
            raise UsageError(f"--out {out}: name a .pdf or an .html file")
        if out.exists():
            raise UsageError(f"{out} exists already; choose another --out")
        settings = Settings()
        try:  # Chromium first: no report is built for a PDF that cannot be printed
            chromium = find_chromium(settings.chromium_path) if kind == ".pdf" else None
            with database(settings) as sessions, transaction(sessions) as session:
                found = session.scalar(select(SubjectRow.id).where(SubjectRow.code == subject))
                if found is None:
                    raise UsageError(f"there is no subject with the code {subject!r}")
                report = build_report(session, subject_id=found)
            data = (
                report.html.encode()
                if chromium is None
                else html_to_pdf(report.html, chromium=chromium)
            )
        except AppError as exc:
            raise UsageError(exc.message) from None
        partial = out.with_name(out.name + ".partial")
        partial.write_bytes(data)
        partial.replace(out)
    stdout.print(f"wrote the report of {subject} to {out} ({len(data)} bytes)", highlight=False)
