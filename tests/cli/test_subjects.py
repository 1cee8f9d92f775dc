"""``exotune subjects create|list|show`` on the embedded SQLite database.

The answers are compared with the API's on SQLite and PostgreSQL in
tests/api/test_subjects_cli.py; here: the tables, every refusal (exit 2, one line, nothing
stored), and lists longer than one page of the service.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from sqlalchemy import func, select
from typer.testing import CliRunner

from exotune.cli import app
from exotune.cli.subjects import _accuracy
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import AuditEventRow, SubjectRow
from exotune.server.schemas.subjects import SubjectAccuracyOut, SubjectCreate
from exotune.server.schemas.trials import SessionCreate
from exotune.server.services.sessions import create_session, end_session
from exotune.server.services.subjects import create_subject
from exotune.server.services.threshold_sets import propose_manual
from exotune.server.services.users import create_user, get_by_email
from exotune.server.settings import Settings

CLINICIAN = "clinician@clinic.example"
OBSERVER = "observer@clinic.example"
FORMER = "former@clinic.example"
runner = CliRunner()


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    """An embedded database with a clinician, an observer and a deactivated clinician."""
    settings = Settings(data_dir=tmp_path / "data")
    engine = make_engine(settings)
    upgrade(engine)
    with transaction(session_factory(engine)) as session:
        for email, role in ((CLINICIAN, "clinician"), (OBSERVER, "observer"), (FORMER, "admin")):
            user = create_user(
                session, email=email, role=role, password="correct horse battery", actor="t"
            )
        user.active = False
    engine.dispose()
    return settings


def cli(settings: Settings, *args: str) -> tuple[int, str, str]:
    result = runner.invoke(app, list(args), env={"EXOTUNE_DATA_DIR": str(settings.data_dir)})
    return result.exit_code, result.stdout, result.stderr


def counts(settings: Settings) -> tuple[int, int]:
    """(subjects, audit entries)."""
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as session:
        found = tuple(
            session.scalar(select(func.count()).select_from(model)) or 0
            for model in (SubjectRow, AuditEventRow)
        )
    engine.dispose()
    return found[0], found[1]


def test_create_stores_the_subject_with_the_audit_entry_of_post_subjects(
    settings: Settings,
) -> None:
    code, out, err = cli(
        settings,
        "subjects", "create", "--code", "P01", "--exo", "other", "--weight-kg", "72.6",
        "--height-cm", "180", "--notes", "knee prosthesis, left side unknown",
        "--as", CLINICIAN,
    )  # fmt: skip
    assert code == 0, err
    assert out == f"created subject P01 (id 1, other) as {CLINICIAN}\n"
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as session:
        subject = session.scalars(select(SubjectRow)).one()
        entry = session.scalars(
            select(AuditEventRow).where(AuditEventRow.action == "subject.created")
        ).one()
        assert (entry.actor, entry.entity_type, entry.entity_id) == (CLINICIAN, "subject", "1")
        assert entry.after == {
            "code": "P01",
            "exo_model": "other",
            "height_cm": 180.0,
            "weight_kg": 72.6,
            "notes": "knee prosthesis, left side unknown",
        }
        assert subject.code == "P01"
    engine.dispose()
    code, out, err = cli(settings, "subjects", "create", "--code", "P02", "--exo", "ewalk",
                         "--as", CLINICIAN, "--json")  # fmt: skip
    assert code == 0, err
    created = json.loads(out)
    assert (created["code"], created["exo_model"], created["weight_kg"]) == ("P02", "ewalk", None)
    assert created["trial_count"] == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--as", OBSERVER],
         f"--as {OBSERVER}: creating a subject needs the clinician role or higher (as POST "
         "/api/v1/subjects does); this user is observer"),
        (["--as", FORMER], f"--as {FORMER}: this account is deactivated; act as an active user"),
        (["--as", "nobody@clinic.example"],
         "--as nobody@clinic.example: there is no user with this email"),
        (["--code", "../P01"],
         "--code '../P01' is not a subject code (1 to 64 letters, digits, '.', '_' or '-', "
         "starting with a letter or digit); choose one that is"),
        (["--code", "=HYPERLINK(1)"], "--code '=HYPERLINK(1)' is not a subject code"),
        (["--exo", "exoboot"], "--exo: Input should be 'ewalk', 'autonomyo' or 'other'"),
        (["--weight-kg", "900"], "--weight-kg: Input should be less than or equal to 500"),
        (["--height-cm", "0"], "--height-cm: Input should be greater than or equal to 40"),
        (["--notes", "x" * 4001], "--notes: Value should have at most 4000 items"),
        (["--code", "TAKEN"],
         "A subject with the code 'TAKEN' already exists. `exotune subjects show TAKEN` shows it."),
    ],
)  # fmt: skip
def test_create_refuses_what_post_subjects_refuses(
    settings: Settings, args: list[str], message: str
) -> None:
    assert cli(settings, "subjects", "create", "--code", "TAKEN", "--exo", "ewalk",
               "--as", CLINICIAN)[0] == 0  # fmt: skip
    before = counts(settings)
    options = {"--code": "P01", "--exo": "ewalk", "--as": CLINICIAN} | dict(
        zip(args[::2], args[1::2], strict=True)
    )
    code, out, err = cli(settings, "subjects", "create", *[x for kv in options.items() for x in kv])
    assert (code, out) == (2, "")
    assert err.startswith("error: ")
    assert message in " ".join(err.split())
    assert len(err.splitlines()) == 1
    assert counts(settings) == before


def _subjects(settings: Settings, codes: list[str]) -> None:
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as session:
        for subject_code in codes:
            create_subject(
                session, subject_in=SubjectCreate(code=subject_code, exo_model="ewalk"), actor="t"
            )
    engine.dispose()


def test_list_shows_every_subject_and_filters_by_code(settings: Settings) -> None:
    codes = [f"S{n:03d}" for n in range(1, 131)] + ["P-knee-01"]  # more than a service page
    _subjects(settings, codes)
    code, out, err = cli(settings, "subjects", "list", "--json")
    assert code == 0, err
    assert [s["code"] for s in json.loads(out)] == sorted(codes)
    code, out, err = cli(settings, "subjects", "list", "--q", "KNEE")
    assert code == 0, err
    assert "1 subject(s) whose code contains 'KNEE'" in out
    assert "P-knee-01" in out
    assert "S001" not in out
    header = next(line for line in out.splitlines() if line.startswith("┃ code"))
    for column in (
        "exo",
        "height",
        "weight",
        "trials",
        "labelled",
        "last trial",
        "approved",
        "accuracy",
    ):
        assert column in header
    code, out, err = cli(settings, "subjects", "list", "--q", "x" * 65)
    assert (code, out) == (2, "")
    assert "error: --q is part of a code: at most 64 characters" in err


def test_show_prints_the_subject_its_sessions_and_threshold_sets(settings: Settings) -> None:
    _subjects(settings, ["P01", "P02"])
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as session:
        user = get_by_email(session, CLINICIAN)
        assert user is not None
        for _ in range(2):
            visit = create_session(
                session, session_in=SessionCreate(subject_id=1), user_id=user.id, actor=CLINICIAN
            )
        end_session(session, session_id=visit.id, actor=CLINICIAN)
        propose_manual(session, subject_id=1, document={"thresholds": {"W-SD": 9.0}}, user=user)
    engine.dispose()
    code, out, err = cli(settings, "subjects", "show", "P01")
    assert code == 0, err
    text = " ".join(out.split())
    assert "Subject P01" in out
    assert "│ sessions │ 2 │" in text
    assert "│ proposals awaiting approval │ 1 │" in text
    assert "Sessions" in out
    assert "open" in out  # the first session was not ended
    assert "Threshold sets" in out
    assert "│ v1 │ proposed │ manual │" in text
    assert CLINICIAN in out
    code, out, err = cli(settings, "subjects", "show", "P01", "--json")
    assert code == 0, err
    shown = json.loads(out)
    assert shown["subject"]["code"] == "P01"
    assert [v["trial_count"] for v in shown["sessions"]] == [0, 0]
    assert [(t["version"], t["status"]) for t in shown["threshold_sets"]] == [(1, "proposed")]
    code, out, err = cli(settings, "subjects", "show", "P02")
    assert code == 0, err
    assert "no sessions" in out
    assert "no threshold sets: its devices run the Table I defaults of ewalk" in out
    code, out, err = cli(settings, "subjects", "show", "P03")
    assert (code, out) == (2, "")
    assert err == (
        "error: There is no subject with the code 'P03'. `exotune subjects list` shows them.\n"
    )


def test_a_subjects_accuracy_reads_with_what_the_user_feels_and_its_basis() -> None:
    found = SubjectAccuracyOut(
        set="approved", version=2, accuracy=85.71, detected=24, labelled=28, trials=5,
        false_switches=1, per_min=0.2, wrong_mode_s=9.84, wrong_mode_pct=3.1,
    )  # fmt: skip
    assert _accuracy(found) == (
        "85.7 % (24/28), 1 false switch, 9.8 s in a wrong mode (approved v2 over 5 labelled trials)"
    )
    defaults = found.model_copy(update={"set": "table_i", "version": None, "trials": 1})
    assert _accuracy(defaults).endswith("(Table I defaults over 1 labelled trial)")
    assert _accuracy(None) == "—"
