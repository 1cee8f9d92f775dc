"""``exotune report``: the subject's report as PDF or HTML from the configured database."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from pypdf import PdfReader
from sqlalchemy.orm import Session
from typer.testing import CliRunner

from api.factories import make_subject, make_user
from api.trialdata import for_subject, simulated
from exotune.cli import app
from exotune.core.trialio import format_trial
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import VisitSessionRow
from exotune.server.services.trial_import import import_trial
from exotune.server.settings import Settings

CODE = "CLI-REP-1"
runner = CliRunner()


def _seed(data_dir: Path) -> None:
    """A subject with one imported labelled trial, in the embedded database of ``data_dir``."""
    engine = make_engine(Settings(data_dir=data_dir))
    upgrade(engine)
    with transaction(session_factory(engine)) as session:
        _subject_with_trial(session)
    engine.dispose()


def _subject_with_trial(session: Session) -> None:
    user = make_user(session, role="clinician")
    subject = make_subject(session, code=CODE)
    visit = VisitSessionRow(subject_id=subject.id, created_by=user.id)
    session.add(visit)
    session.flush()
    import_trial(
        session,
        session_id=visit.id,
        data=format_trial(for_subject(simulated(), CODE)).encode(),
        filename="t.csv",
        user_id=user.id,
        actor="system",
    )


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    """A data directory whose embedded database holds the subject."""
    path = tmp_path / "data"
    _seed(path)
    return path


def cli(data_dir: Path, *args: str | Path) -> tuple[int, str, str]:
    env: dict[str, str | None] = {"EXOTUNE_DATA_DIR": str(data_dir), "EXOTUNE_DATABASE_URL": None}
    result = runner.invoke(app, [str(a) for a in args], env=env)
    return result.exit_code, result.stdout, result.stderr


def test_report_as_pdf(data_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.pdf"
    code, stdout, stderr = cli(data_dir, "report", "--subject", CODE, "--out", out)
    assert code == 0, stderr
    assert f"wrote the report of {CODE} to {out}" in " ".join(stdout.split())
    reader = PdfReader(io.BytesIO(out.read_bytes()))
    text = " ".join(page.extract_text() or "" for page in reader.pages)
    assert CODE in text
    assert "W-SA" in text
    assert not out.with_name("r.pdf.partial").exists()


def test_report_as_html(data_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.html"
    code, _, stderr = cli(data_dir, "report", "--subject", CODE, "--out", out)
    assert code == 0, stderr
    html = out.read_text()
    assert html.startswith("<!DOCTYPE html>")
    assert f'data-hook="report-subject">{CODE}<' in html
    assert "<svg" in html


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--subject", "NOPE", "--out", "x.pdf"], "no subject with the code 'NOPE'"),
        (["--subject", CODE, "--out", "x.txt"], "name a .pdf or an .html file"),
    ],
)
def test_report_user_errors(data_dir: Path, tmp_path: Path, args: list[str], needle: str) -> None:
    args = [str(tmp_path / a) if a.startswith("x.") else a for a in args]
    code, _, stderr = cli(data_dir, "report", *args)
    assert code == 2
    assert needle in " ".join(stderr.split())
    assert "Traceback" not in stderr


def test_report_refuses_to_overwrite(data_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.html"
    out.write_text("keep me")
    code, _, stderr = cli(data_dir, "report", "--subject", CODE, "--out", out)
    assert code == 2
    assert "exists already" in stderr
    assert out.read_text() == "keep me"


def test_report_pdf_without_chromium_says_what_to_install(data_dir: Path, tmp_path: Path) -> None:
    env: dict[str, str | None] = {
        "EXOTUNE_DATA_DIR": str(data_dir),
        "EXOTUNE_DATABASE_URL": None,
        "EXOTUNE_CHROMIUM_PATH": "/nonexistent/chromium",
    }
    out = tmp_path / "r.pdf"
    result = runner.invoke(app, ["report", "--subject", CODE, "--out", str(out)], env=env)
    assert result.exit_code == 2
    message = " ".join(result.stderr.split())
    assert "EXOTUNE_CHROMIUM_PATH" in message
    assert "apt-get install chromium" in message
    assert not out.exists()
