"""``exotune export-trials`` and ``exotune export-cohort`` on an embedded (SQLite) database."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exotune.cli import app
from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial, read_trial
from exotune.core.types import TRANSITIONS
from exotune.interchange.parquet import read_parquet_trial
from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import TrialRow
from exotune.server.schemas.subjects import SubjectCreate
from exotune.server.schemas.trials import SessionCreate
from exotune.server.services.samples import load_samples
from exotune.server.services.sessions import create_session, start_trial
from exotune.server.services.subjects import create_subject
from exotune.server.services.trial_export import COHORT_COLUMNS
from exotune.server.services.trial_import import import_trial
from exotune.server.services.users import create_user
from exotune.server.settings import Settings

CODE = "CLI-EXP-1"
runner = CliRunner()


def _trials() -> list[Trial]:
    cohort = simulate_cohort(1, seed=4, exo_model="ewalk", profile="typical", n_trials=2)
    return [t.trial for t in cohort[0][1]]


@pytest.fixture(scope="module")
def database(tmp_path_factory: pytest.TempPathFactory) -> tuple[Settings, list[int]]:
    """A subject with two sessions: two imported trials in the first, one empty trial in the
    second; and a second subject without sessions. Returns the settings and the trial ids."""
    settings = Settings(data_dir=tmp_path_factory.mktemp("db") / "data")
    engine = make_engine(settings)
    upgrade(engine)
    with transaction(session_factory(engine)) as s:
        user = create_user(
            s, email="c@example.org", role="clinician", password="correct horse battery", actor="t"
        )
        subject = create_subject(
            s, subject_in=SubjectCreate(code=CODE, exo_model="ewalk"), actor="t"
        )
        create_subject(
            s, subject_in=SubjectCreate(code="CLI-EXP-2", exo_model="autonomyo"), actor="t"
        )
        first, second = (
            create_session(
                s, session_in=SessionCreate(subject_id=subject.id), user_id=user.id, actor="t"
            )
            for _ in range(2)
        )
        ids = []
        for n, trial in enumerate(_trials(), start=1):
            text = format_trial(trial).replace("# subject: SIM-001", f"# subject: {CODE}")
            stored = import_trial(
                s,
                session_id=first.id,
                data=text.encode(),
                filename=f"t{n}.csv",
                user_id=user.id,
                actor="t",
            )
            ids.append(stored.id)
        start_trial(s, session_id=second.id, actor="t")  # no samples: not exported
    engine.dispose()
    return settings, ids


def cli(settings: Settings, *args: str | Path) -> tuple[int, str, str]:
    env = {"EXOTUNE_DATA_DIR": str(settings.data_dir)}
    result = runner.invoke(app, [str(a) for a in args], env=env)
    return result.exit_code, result.stdout, result.stderr


def _stored(settings: Settings, trial_id: int) -> dict[str, np.ndarray]:
    engine = make_engine(settings)
    try:
        with transaction(session_factory(engine)) as s:
            return load_samples(s, trial=s.get_one(TrialRow, trial_id))
    finally:
        engine.dispose()


def test_export_trials_as_csv_and_parquet(
    database: tuple[Settings, list[int]], tmp_path: Path
) -> None:
    settings, ids = database
    code, stdout, stderr = cli(
        settings, "export-trials", "--subject", CODE, "--out", tmp_path / "csv"
    )
    assert code == 0, stderr
    assert f"exported 2 trials of subject {CODE}" in stdout
    names = sorted(p.name for p in (tmp_path / "csv").iterdir())
    assert names == [f"{CODE}_1-1.csv", f"{CODE}_1-2.csv"]
    code, _, stderr = cli(
        settings,
        "export-trials",
        "--subject",
        CODE,
        "--out",
        tmp_path / "pq",
        "--format",
        "parquet",
    )
    assert code == 0, stderr
    assert sorted(p.name for p in (tmp_path / "pq").iterdir()) == [
        f"{CODE}_1-1.parquet",
        f"{CODE}_1-2.parquet",
    ]
    for n, (trial_id, simulated) in enumerate(zip(ids, _trials(), strict=True), start=1):
        from_csv = read_trial(tmp_path / "csv" / f"{CODE}_1-{n}.csv")
        path = tmp_path / "pq" / f"{CODE}_1-{n}.parquet"
        from_parquet = read_parquet_trial(path.read_bytes(), path.name)
        stored = _stored(settings, trial_id)
        for trial in (from_csv, from_parquet):
            assert trial.subject == CODE
            np.testing.assert_array_equal(trial.time_s, stored["time_s"])
            np.testing.assert_array_equal(trial.thigh_angle_deg, stored["thigh_angle_deg"])
            np.testing.assert_array_equal(trial.grf, stored["grf"])
            np.testing.assert_array_equal(trial.mode, simulated.mode)
            assert trial.fsm_mode is None
            assert trial.thigh_velocity_deg_s is None
        assert dict(from_csv.metadata) == dict(from_parquet.metadata)


def test_export_trials_refuses_to_overwrite(
    database: tuple[Settings, list[int]], tmp_path: Path
) -> None:
    settings, _ = database
    assert cli(settings, "export-trials", "--subject", CODE, "--out", tmp_path)[0] == 0
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    (tmp_path / f"{CODE}_1-1.csv").unlink()
    code, _, stderr = cli(settings, "export-trials", "--subject", CODE, "--out", tmp_path)
    assert code == 2
    assert f"{CODE}_1-2.csv exists already (1 of the 2 files would be overwritten)" in stderr
    assert "Traceback" not in stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"{CODE}_1-2.csv"]
    assert (tmp_path / f"{CODE}_1-2.csv").read_bytes() == before[f"{CODE}_1-2.csv"]


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["--subject", "NOBODY"], "There is no subject with the code 'NOBODY'."),
        (["--subject", CODE, "--format", "xlsx"], "--format must be csv or parquet, not 'xlsx'"),
    ],
)
def test_export_trials_errors(
    database: tuple[Settings, list[int]], tmp_path: Path, args: list[str], needle: str
) -> None:
    code, _, stderr = cli(database[0], "export-trials", *args, "--out", tmp_path / "out")
    assert code == 2
    assert needle in " ".join(stderr.split())
    assert not (tmp_path / "out").exists()


def test_export_trials_into_a_file_is_refused(
    database: tuple[Settings, list[int]], tmp_path: Path
) -> None:
    target = tmp_path / "file.csv"
    target.write_text("x")
    code, _, stderr = cli(database[0], "export-trials", "--subject", CODE, "--out", target)
    assert code == 2
    assert "is a file; give a folder" in stderr


def test_export_cohort(database: tuple[Settings, list[int]], tmp_path: Path) -> None:
    settings, _ = database
    out = tmp_path / "cohort.csv"
    code, stdout, stderr = cli(settings, "export-cohort", "--out", out)
    assert code == 0, stderr
    assert "(12 rows)" in stdout
    with out.open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        assert tuple(reader.fieldnames or ()) == COHORT_COLUMNS
        rows = list(reader)
    assert [(r["subject"], r["transition"]) for r in rows] == [
        (code, t.value) for code in (CODE, "CLI-EXP-2") for t in TRANSITIONS
    ]
    first = rows[0]
    assert (first["sessions"], first["trials"], first["labelled_trials"]) == ("2", "3", "2")
    assert first["default_accuracy_pct"] == "100.0"
    assert first["approved_version"] == ""
    assert not list(tmp_path.glob("*.partial"))
    code, _, stderr = cli(settings, "export-cohort", "--out", out)
    assert code == 2
    assert "exists already" in stderr
