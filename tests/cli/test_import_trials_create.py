"""``exotune import-trials`` with prosthesis-like logs: warnings, --create-subject, a dry run
for a subject that does not exist yet (embedded SQLite; PostgreSQL in tests/api).

The logs are re-shaped from the real OpenSim walking recording (tests/prosthesis_logs.py).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from sqlalchemy import func, select
from typer.testing import CliRunner

from exotune.cli import app
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import AuditEventRow, SubjectRow, TrialRow, VisitSessionRow
from exotune.server.services.users import create_user
from exotune.server.settings import Settings
from prosthesis_logs import MAPPING_TOML, opensim_walk, write_logs

CLINICIAN = "clinician@clinic.example"
OBSERVER = "observer@clinic.example"
runner = CliRunner()


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    """An embedded database with a clinician and an observer, and no subject."""
    settings = Settings(data_dir=tmp_path / "data")
    engine = make_engine(settings)
    upgrade(engine)
    with transaction(session_factory(engine)) as session:
        for email, role in ((CLINICIAN, "clinician"), (OBSERVER, "observer")):
            create_user(
                session, email=email, role=role, password="correct horse battery", actor="t"
            )
    engine.dispose()
    return settings


@pytest.fixture
def logs(tmp_path: Path) -> Path:
    """A folder of two logs (plain, and with a stuck IMU: a warning) and the mapping file."""
    write_logs(tmp_path / "logs", opensim_walk(), ("plain", "stuck"))
    (tmp_path / "prosthesis.toml").write_text(MAPPING_TOML)
    return tmp_path / "logs"


def cli(settings: Settings, *args: str | Path) -> tuple[int, str, str]:
    result = runner.invoke(
        app,
        [str(a) for a in args],
        env={"EXOTUNE_DATA_DIR": str(settings.data_dir), "COLUMNS": "200"},
    )
    return result.exit_code, result.stdout, result.stderr


def rows(settings: Settings) -> dict[str, int]:
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as session:
        found = {
            m.__tablename__: session.scalar(select(func.count()).select_from(m)) or 0
            for m in (SubjectRow, VisitSessionRow, TrialRow, AuditEventRow)
        }
    engine.dispose()
    return found


def test_a_dry_run_for_a_subject_not_there_yet_says_what_it_could_not_check(
    settings: Settings, logs: Path
) -> None:
    before = rows(settings)
    mapping = logs.parent / "prosthesis.toml"
    code, out, err = cli(
        settings, "import-trials", logs, "--subject", "P01", "--mapping", mapping, "--dry-run"
    )
    assert code == 0, err
    text = " ".join(out.split())
    assert "warnings ┃" in out  # the table's column
    assert "warning: log_stuck.csv, line 1252, column thigh_angle: the value " in text
    assert (
        " repeats on 750 samples (3 s, lines 1252-2001): is the sensor stuck there? (the "
        "samples are imported as they are)" in text
    )
    assert (
        "not checked: subject P01 does not exist: the files' exoskeleton against the "
        "subject's (give --create-subject --exo MODEL to check it, or create the subject "
        "first)" in text
    )
    assert "dry run: 2 file(s) would be imported; nothing stored" in out
    code, out, err = cli(settings, "import-trials", logs, "--subject", "P01",
                         "--mapping", mapping, "--dry-run", "--json")  # fmt: skip
    assert code == 0, err
    answer = json.loads(out)
    assert (answer["ok"], answer["warnings"], answer["subject_created"]) == (True, 1, False)
    assert [len(f["warnings"]) for f in answer["files"]] == [0, 1]
    assert answer["files"][1]["warnings"][0]["column"] == "thigh_angle"
    assert answer["not_checked"][0].startswith("subject P01 does not exist")
    assert rows(settings) == before
    # A real import needs the subject, or --create-subject.
    code, _, err = cli(settings, "import-trials", logs, "--subject", "P01",
                       "--mapping", mapping, "--as", CLINICIAN)  # fmt: skip
    assert code == 2
    assert (
        "--subject P01: there is no subject with this code; create it with --create-subject "
        "--exo MODEL [--weight-kg KG], or check it first with --dry-run" in " ".join(err.split())
    )


def test_create_subject_creates_it_with_its_audit_entry_and_imports(
    settings: Settings, logs: Path
) -> None:
    mapping = logs.parent / "prosthesis.toml"
    args = ("import-trials", logs, "--subject", "P01", "--mapping", mapping, "--create-subject",
            "--exo", "other", "--weight-kg", "72.6", "--as", CLINICIAN)  # fmt: skip
    before = rows(settings)
    code, out, err = cli(settings, *args, "--json")
    assert code == 0, err
    answer = json.loads(out)
    assert answer["subject_created"] is True
    assert len(answer["trials"]) == 2
    assert [len(f["warnings"]) for f in answer["files"]] == [0, 1]  # stored, and said
    after = rows(settings)
    assert after["subjects"] - before["subjects"] == 1
    assert after["trials"] - before["trials"] == 2
    # subject.created + session.created + 2 x trial.imported
    assert after["audit_events"] - before["audit_events"] == 4
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as session:
        subject = session.scalars(select(SubjectRow)).one()
        assert (subject.code, subject.exo_model, subject.weight_kg) == ("P01", "other", 72.6)
        entry = session.scalars(
            select(AuditEventRow).where(AuditEventRow.action == "subject.created")
        ).one()
        assert (entry.actor, entry.entity_id) == (CLINICIAN, str(subject.id))
        assert entry.after == {"code": "P01", "exo_model": "other", "height_cm": None,
                               "weight_kg": 72.6, "notes": None}  # fmt: skip
        trial = session.scalars(select(TrialRow)).first()
        assert trial is not None
        assert trial.file_metadata["leg_as_recorded"] == "unknown"
    engine.dispose()
    code, out, err = cli(settings, *args)  # again: the subject exists now
    assert code == 2
    assert "A subject with the code 'P01' already exists; drop --create-subject" in err


def test_create_subject_stores_nothing_when_a_file_has_a_problem(
    settings: Settings, logs: Path
) -> None:
    write_logs(logs, opensim_walk(), ("radians",))
    before = rows(settings)
    code, out, err = cli(settings, "import-trials", logs, "--subject", "P01", "--mapping",
                         logs.parent / "prosthesis.toml", "--create-subject", "--exo", "other",
                         "--as", CLINICIAN)  # fmt: skip
    assert code == 1
    assert 'it looks like radians; set angle.unknown.unit = "rad"' in " ".join(out.split())
    assert "error: 1 problem; nothing was imported" in err
    assert rows(settings) == before  # no subject either


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--create-subject", "--as", OBSERVER, "--exo", "other"],
         f"--as {OBSERVER}: creating a subject needs the clinician role or higher (as POST "
         "/api/v1/subjects does); this user is observer"),
        (["--create-subject", "--dry-run"],
         "--create-subject needs --exo MODEL (ewalk, autonomyo or other)"),
        (["--create-subject", "--dry-run", "--exo", "ewalk", "--weight-kg", "900"],
         "--weight-kg: Input should be less than or equal to 500"),
        (["--create-subject", "--dry-run", "--exo", "exoboot"],
         "--exo: Input should be 'ewalk', 'autonomyo' or 'other'"),
        (["--dry-run", "--exo", "ewalk"],
         "--exo describe a subject to create: add --create-subject"),
        (["--dry-run", "--session", "1"], "--session 1: subject P01 does not exist yet"),
        (["--dry-run", "--leg", "both"], "--leg must be left, right or unknown, got 'both'"),
    ],
)  # fmt: skip
def test_subject_options_are_checked_as_the_api_checks_them(
    settings: Settings, logs: Path, args: list[str], message: str
) -> None:
    before = rows(settings)
    code, _, err = cli(settings, "import-trials", logs, "--subject", "P01",
                       "--mapping", logs.parent / "prosthesis.toml", *args)  # fmt: skip
    assert code == 2
    assert message in " ".join(err.split())
    assert rows(settings) == before


def test_a_dry_run_with_create_subject_checks_the_body_mass_of_percent_body_weight(
    settings: Settings, logs: Path
) -> None:
    """A GRF in %BW: --weight-kg given, checked; not given, the problem of every file."""
    toml = logs.parent / "bw.toml"
    toml.write_text(MAPPING_TOML.replace('unit = "N"', 'unit = "%BW"'))
    base = ("import-trials", logs, "--subject", "P01", "--mapping", toml, "--dry-run", "--json",
            "--create-subject", "--exo", "other")  # fmt: skip
    code, out, _ = cli(settings, *base)
    assert code == 1
    problems = [p["message"] for f in json.loads(out)["files"] for p in f["problems"]]
    no_mass = (
        "grf.unknown.unit is '%BW': converting it to newtons needs the subject's body mass, "
        "and subject P01 has none; give it its weight_kg (PATCH /api/v1/subjects/{id}, or "
        '--weight-kg with import-trials --create-subject), or use grf.unknown.unit = "raw" '
        "(offline, only the GRF's shape matters)"
    )
    assert problems == [no_mass, no_mass]
    code, out, err = cli(settings, *base, "--weight-kg", "70")
    assert code == 0, err
    assert json.loads(out)["not_checked"] == []
    code, out, err = cli(settings, *base[:8])  # without --create-subject: not checked, said
    assert code == 0, err
    assert json.loads(out)["not_checked"][1] == (
        "the GRF in %BW against the subject's body mass (add --weight-kg with "
        "--create-subject); its shape was checked in %BW"
    )
