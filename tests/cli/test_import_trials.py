"""``exotune import-trials``: a folder of recorded files into a session (embedded SQLite).

The ExoMove-layout files are SYNTHETIC (tests/recordings_synth.py). The same command on
PostgreSQL is tested in tests/api/test_trial_import_mapping.py.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import pytest
from sqlalchemy import func, select
from typer.testing import CliRunner

from exotune.cli import app
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import AuditEventRow, TrialRow, VisitSessionRow
from exotune.server.schemas.subjects import SubjectCreate
from exotune.server.schemas.trials import SessionCreate
from exotune.server.services.sessions import create_session
from exotune.server.services.subjects import create_subject
from exotune.server.services.users import create_user
from exotune.server.settings import Settings
from recordings_synth import write_exomove_folder

EMAIL = "importer@clinic.example"
runner = CliRunner()


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    """An embedded database: one clinician, subjects S01 and S02, a session (id 1) of S02."""
    settings = Settings(data_dir=tmp_path / "data")
    engine = make_engine(settings)
    upgrade(engine)
    with transaction(session_factory(engine)) as session:
        user = create_user(
            session, email=EMAIL, role="clinician", password="correct horse battery", actor="t"
        )
        subjects = [
            create_subject(
                session, subject_in=SubjectCreate(code=code, exo_model="ewalk"), actor="t"
            )
            for code in ("S01", "S02")
        ]
        visit = create_session(
            session,
            session_in=SessionCreate(subject_id=subjects[1].id),
            user_id=user.id,
            actor=EMAIL,
        )
        assert visit.id == 1
    engine.dispose()
    return settings


def counts(settings: Settings) -> tuple[int, int, int]:
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as session:
        found = tuple(
            session.scalar(select(func.count()).select_from(m)) or 0
            for m in (TrialRow, VisitSessionRow, AuditEventRow)
        )
    engine.dispose()
    return found  # type: ignore[return-value]


def cli(settings: Settings, *args: str | Path) -> tuple[int, str, str]:
    result = runner.invoke(
        app,
        [str(a) for a in args],
        env={"EXOTUNE_DATA_DIR": str(settings.data_dir), "COLUMNS": "200"},
    )
    return result.exit_code, result.stdout, result.stderr


def test_a_synthetic_exomove_folder_is_imported(settings: Settings, tmp_path: Path) -> None:
    paths = write_exomove_folder(tmp_path / "rec", subject="S01", n_files=2)
    trials, visits, events = counts(settings)
    code, out, err = cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        "S01",
        "--preset",
        "exomove",
        "--as",
        EMAIL,
        "--json",
    )
    assert code == 0, err
    result = json.loads(out)
    assert result["session_id"] == 2
    digests = [hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(paths)]
    assert [t["sha256"] for t in result["trials"]] == digests
    assert [(f["sha256"], f["trial_id"]) for f in result["files"]] == [
        (t["sha256"], t["id"]) for t in result["trials"]
    ]
    assert result["trials"][0]["name"] == "eWalk/S01/trial_1.csv"  # printed, not stored
    assert counts(settings) == (trials + 2, visits + 1, events + 3)  # session + 2 trials
    engine = make_engine(settings)
    with transaction(session_factory(engine)) as session:
        stored = session.scalars(select(TrialRow).where(TrialRow.session_id == 2)).all()
        assert [t.name for t in stored] == [None, None]
        entries = session.scalars(
            select(AuditEventRow).where(AuditEventRow.action == "trial.imported")
        ).all()
        assert [e.after["file_sha256"] for e in entries if e.after] == digests
    engine.dispose()

    code, out, err = cli(settings, "import-trials", tmp_path / "rec", "--subject", "S01",
                         "--preset", "exomove", "--as", EMAIL)  # fmt: skip
    assert code == 0, err
    assert "imported 2 trial(s) into session 3 of subject S01" in out
    assert f"eWalk/S01/trial_1.csv → trial 1 (id 3), sha256 {digests[0]}" in out


def test_a_dry_run_prints_the_table_and_stores_nothing(settings: Settings, tmp_path: Path) -> None:
    write_exomove_folder(tmp_path / "rec", subject="S01", n_files=1)
    before = counts(settings)
    code, out, err = cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        "S01",
        "--preset",
        "exomove",
        "--dry-run",
    )
    assert code == 0, err
    assert "dry run: 1 file(s) would be imported; nothing stored" in out
    for column in ("samples", "rate (Hz)", "resampled", "labels", "problems"):
        assert column in out
    assert counts(settings) == before


def test_problems_are_printed_one_a_line_and_exit_1(settings: Settings, tmp_path: Path) -> None:
    (path,) = write_exomove_folder(tmp_path / "rec", subject="S01", n_files=1)
    lines = path.read_text().split("\n")
    lines[3] = lines[3].replace(lines[3].split(",")[2], "nan", 1)
    lines[7] = ",".join([*lines[7].split(",")[:5], "jump"])
    path.write_text("\n".join(lines))
    before = counts(settings)
    code, out, err = cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        "S01",
        "--preset",
        "exomove",
        "--as",
        EMAIL,
    )
    assert code == 1
    assert (
        "eWalk/S01/trial_1.csv, line 4, column hip_flexion_left: value 'nan' is not a finite "
        "number" not in out
    )  # the left leg is not imported, so its values are not read
    assert (
        "eWalk/S01/trial_1.csv, line 8, column label: unknown transition marker 'jump'; "
        "known: W-S, S-W, W-SA, SA-W, W-SD, SD-W (add it to labels.markers, or to "
        "labels.blank)" in " ".join(out.split())
    )
    assert "error: 1 problem; nothing was imported" in err
    assert counts(settings) == before
    code, out, _ = cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        "S01",
        "--preset",
        "exomove",
        "--leg",
        "left",
        "--dry-run",
        "--json",
    )
    assert code == 1
    (result,) = json.loads(out)["files"]
    assert [p["line"] for p in result["problems"]] == [8]  # the marker
    # One NaN of the left leg's angle is a sensor's dropout, bridged (and said), not a problem.
    assert result["warnings"] == [
        {
            "line": 4,
            "column": "hip_flexion_left",
            "message": "no value (NaN) on 1 sample(s) in 1 run(s), bridged by linear "
            "interpolation (the longest 0.02 s, lines 4-4; at most time.max_gap_s = 0.1 s)",
        }
    ]


def test_files_of_another_subject_and_an_existing_session(
    settings: Settings, tmp_path: Path
) -> None:
    write_exomove_folder(tmp_path / "rec", subject="S01", n_files=1)
    code, out, _ = cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        "S02",
        "--preset",
        "exomove",
        "--as",
        EMAIL,
    )
    assert code == 1
    assert (
        "eWalk/S01/trial_1.csv: the file is of subject 'S01' (from its name) but the import "
        "is for subject 'S02'" in " ".join(out.split())
    )
    code, out, err = cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        "S01",
        "--preset",
        "exomove",
        "--as",
        EMAIL,
        "--session",
        "1",
    )
    assert code == 2
    assert "--session 1: no session of subject S01" in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--preset", "nope", "--dry-run"],
            "The mapping is not valid: mapping key 'preset': no preset 'nope'",
        ),
        (["--preset", "exomove"], "give --as EMAIL: the user recorded as the importer"),
        (
            ["--preset", "exomove", "--leg", "both"],
            "--leg must be left, right or unknown, got 'both'",
        ),
        (["--preset", "exomove", "--as", "nobody@x.org"], "--as nobody@x.org: there is no user"),
        (["--dry-run"], "no files matching *.csv, *.parquet in"),
    ],
)
def test_usage_errors_exit_2(
    settings: Settings, tmp_path: Path, args: list[str], message: str
) -> None:
    write_exomove_folder(tmp_path / "rec", subject="S01", n_files=1)
    code, _, err = cli(settings, "import-trials", tmp_path / "rec", "--subject", "S01", *args)
    assert code == 2
    assert message in " ".join(err.split())


def test_a_mapping_file_correcting_the_preset(settings: Settings, tmp_path: Path) -> None:
    (path,) = write_exomove_folder(tmp_path / "rec", subject="S01", n_files=1)
    path.write_text(path.read_text().replace("grf_right", "Force R", 1))
    fix = tmp_path / "fix.toml"
    fix.write_text('extends = "exomove"\nname = "lab"\n[grf.right]\ncolumn = "Force R"\n')
    code, out, err = cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        "S01",
        "--mapping",
        fix,
        "--dry-run",
        "--json",
    )
    assert code == 0, err
    assert json.loads(out)["files"][0]["samples"] == 1500
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "exomove"\n[grf.right]\ncolum = "Force R"\n')
    code, _, err = cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        "S01",
        "--mapping",
        bad,
        "--dry-run",
    )
    assert code == 2
    assert "mapping key 'grf.right.colum': unknown key; did you mean 'grf.right.column'?" in (
        " ".join(err.split())
    )


def test_a_mapping_file_may_have_a_name_pattern(settings: Settings, tmp_path: Path) -> None:
    write_exomove_folder(tmp_path / "rec", subject="S01", n_files=1)
    own = tmp_path / "own.toml"
    own.write_text(
        'extends = "exomove"\nname = "lab"\n'
        "name_pattern = '(?P<subject>S\\d+)/trial_(?P<trial>\\d+)\\.csv$'\n"
    )
    code, out, err = cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        "S01",
        "--mapping",
        own,
        "--dry-run",
        "--json",
    )
    assert code == 0, err
    assert json.loads(out)["files"][0]["problems"] == []
    code, out, _ = cli(
        settings,
        "import-trials",
        tmp_path / "rec",
        "--subject",
        "S02",
        "--mapping",
        own,
        "--dry-run",
        "--json",
    )
    assert code == 1
    assert [p["message"] for p in json.loads(out)["files"][0]["problems"]] == [
        "the file is of subject 'S01' (from its name) but the import is for subject 'S02'"
    ]


def test_the_exoskeleton_of_the_folders_own_path_is_checked(
    settings: Settings, tmp_path: Path
) -> None:
    """Importing …/autonomyo/S01 into an eWalk subject: the folder's own name says autonomyo."""
    (source,) = write_exomove_folder(tmp_path / "rec", subject="S01", n_files=1)
    folder = tmp_path / "exomove" / "autonomyo" / "S01"
    folder.mkdir(parents=True)
    (folder / "trial_1.csv").write_bytes(source.read_bytes())
    args = ("--subject", "S01", "--preset", "exomove", "--dry-run", "--json")
    code, out, _ = cli(settings, "import-trials", folder, *args)
    assert code == 1
    (result,) = json.loads(out)["files"]
    assert result["name"] == "trial_1.csv"  # names stay relative to the folder
    assert [p["message"] for p in result["problems"]] == [
        "the file is of exoskeleton 'autonomyo' (from its path) but the subject's exoskeleton "
        "is 'ewalk'"
    ]
    code, out, err = cli(settings, "import-trials", source.parent, *args)
    assert code == 0, err
    assert json.loads(out)["files"][0]["problems"] == []
