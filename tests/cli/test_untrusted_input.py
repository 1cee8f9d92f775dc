"""The CLI and input it should not trust: forged zips, subject codes, folders (issue 17, finding 3).

Each refusal is one ``error:`` line on stderr and exit code 2, never a traceback; the zip
tests on both databases are in tests/api/test_bundle_trust.py.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import update
from typer.testing import CliRunner

from bundles import CLINICIAN, CODE, PASSWORD, Docs, build_source, forge
from exotune.cli import app
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import SubjectRow
from exotune.server.services.users import create_user
from exotune.server.settings import Settings

runner = CliRunner()


def cli(settings: Settings, *args: str | Path) -> tuple[int, str, str]:
    env = {"EXOTUNE_DATA_DIR": str(settings.data_dir)}
    result = runner.invoke(app, [str(a) for a in args], env=env)
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> tuple[Settings, Path]:
    """A database with the bundle subject, and its zip."""
    root = tmp_path_factory.mktemp("untrusted")
    settings = Settings(data_dir=root / "data")
    build_source(settings)
    out = root / f"{CODE}.zip"
    code, _, stderr = cli(settings, "export", "--subject", CODE, "--out", out)
    assert code == 0, stderr
    return settings, out


def _one_error_line(code: int, stderr: str) -> str:
    assert code == 2, stderr
    assert "Traceback" not in stderr
    assert stderr.startswith("error: ")
    assert stderr.count("\n") == 1, stderr
    return stderr


def test_a_bad_status_in_a_zip_is_one_line_not_a_traceback(
    source: tuple[Settings, Path], tmp_path: Path
) -> None:
    """As a process (a traceback would be on stderr): the import names the bad field."""

    def bad_status(docs: Docs) -> None:
        docs["sessions.json"][0]["trials"][0]["status"] = "bogus"

    forged = forge(source[1], tmp_path / "bad.zip", bad_status)
    target = Settings(data_dir=tmp_path / "data")
    engine = make_engine(target)
    upgrade(engine)
    with transaction(session_factory(engine)) as s:  # the creator has an account: no refusal
        create_user(s, email=CLINICIAN, role="clinician", password=PASSWORD, actor="t")
    engine.dispose()
    exe = shutil.which("exotune", path=str(Path(sys.executable).parent))
    assert exe
    proc = subprocess.run(
        [exe, "import", str(forged), "--as", CLINICIAN],
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
        env=os.environ | {"EXOTUNE_DATA_DIR": str(tmp_path / "data")},
    )
    stderr = _one_error_line(proc.returncode, proc.stderr)
    assert "sessions.json, [0].trials[0].status:" in stderr


def _recode(settings: Settings, old: str, new: str) -> None:
    """Give a stored subject a code the API refuses, as an older import could."""
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as s:
        s.execute(update(SubjectRow).where(SubjectRow.code == old).values(code=new))
    engine.dispose()


def test_export_trials_never_writes_outside_its_folder(
    source: tuple[Settings, Path], tmp_path: Path
) -> None:
    settings = source[0]
    escaped = "../../../escaped"
    out = tmp_path / "a" / "b" / "c" / "out"
    _recode(settings, CODE, escaped)
    try:
        code, _, stderr = cli(settings, "export-trials", "--subject", escaped, "--out", out)
    finally:
        _recode(settings, escaped, CODE)
    assert "--subject '../../../escaped' is not a subject code" in _one_error_line(code, stderr)
    assert [p for p in tmp_path.rglob("*") if p.is_file()] == []


@pytest.mark.parametrize("command", ["export", "export-trials", "import-trials"])
def test_a_subject_option_must_be_a_code(
    source: tuple[Settings, Path], tmp_path: Path, command: str
) -> None:
    settings = source[0]
    args: list[str | Path] = [command, "--subject", "S01\r\nX", "--out", tmp_path / "x"]
    if command == "import-trials":
        args = [command, tmp_path, "--subject", "S01\r\nX", "--as", CLINICIAN]
    code, _, stderr = cli(settings, *args)
    assert "is not a subject code (1 to 64 letters" in _one_error_line(code, stderr)
    assert not (tmp_path / "x").exists()
