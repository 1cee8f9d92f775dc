"""`exotune train --population-out`, `exotune tune --population`, and `--pair all` with a gap.

The statistics file of SBA holds TH_tr and ICF_tr of one training run, in the shape of the
packaged files; `tune --pair all` tunes the pairs that have labelled transitions and says
which it left alone.
"""

from __future__ import annotations

import json
from dataclasses import replace
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from exotune.cli import app
from exotune.core.pipeline import process_trial
from exotune.core.trialio import read_trial, write_trial
from exotune.core.tuning import PopulationStats, sba_estimate
from exotune.core.types import Mode, Pair, ThresholdSet, Transition

runner = CliRunner()
BASE = ThresholdSet.default("ewalk")


def run(*args: str | Path) -> tuple[int, str, str]:
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="module")
def subject(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """One simulated small-step-descent subject, five protocol trials."""
    out = tmp_path_factory.mktemp("outlier")
    code, _, stderr = run(
        "simulate", "--out", out, "--subjects", "1", "--seed", "1", "--profile", "outlier"
    )
    assert code == 0, stderr
    return sorted(out.glob("SIM-001/trial-*.csv"))


def test_train_writes_th_tr_and_icf_tr_of_the_run(subject: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "population.json"
    code, stdout, stderr = run("train", *subject, "--population-out", out, "--json")
    assert code == 0, stderr
    training = json.loads(stdout)
    written = json.loads(out.read_text())
    packaged = json.loads(
        (files("exotune.core.tuning") / "data" / "population_icf_ewalk.json").read_text()
    )
    assert set(written) == set(packaged) - {"simulation"}  # the packaged files' shape
    assert written["thresholds"] == training["thresholds"]["thresholds"]
    assert written["untrained"] == training["untrained"]
    assert written["stats"] == training["positive_stats"]
    assert written["data"] == "simulated"
    assert written["provenance"].startswith("SIMULATED, not measured: 5 labelled trials of 1")
    assert (written["n_trials"], written["n_subjects"], written["method"]) == (5, 1, "lr")

    # `tune --population` scales that run's TH_tr by that run's ICF_tr.
    code, stdout, stderr = run(
        "tune", *subject, "--method", "sba", "--pair", "SD", "--population", out, "--json"
    )
    assert code == 0, stderr
    tuned = ThresholdSet.from_dict(json.loads(stdout)["thresholds"])
    train = [process_trial(read_trial(f), BASE) for f in subject[:2]]
    want = sba_estimate(train, Pair.STAIR_DESCENT, PopulationStats.from_dict(written)).values
    assert (tuned[Transition.W_SD], tuned[Transition.SD_W]) == pytest.approx(want)


def test_tune_refuses_a_population_file_it_cannot_use(subject: list[Path], tmp_path: Path) -> None:
    other = tmp_path / "autonomyo.json"
    other.write_text(
        (files("exotune.core.tuning") / "data" / "population_icf_autonomyo.json").read_text()
    )
    broken = tmp_path / "broken.json"
    broken.write_text('{"exo_model": "ewalk"}')
    for path, needle in (
        (other, "describes a autonomyo population; pass --exo autonomyo"),
        (broken, "is no population statistics file"),
        (tmp_path / "missing.json", "cannot read"),
    ):
        code, stdout, stderr = run("tune", *subject, "--method", "sba", "--population", path)
        assert code == 2, stderr
        assert stdout == ""
        assert needle in stderr
        assert "Traceback" not in stderr


def _without_descent(files_in: list[Path], out: Path) -> list[Path]:
    """Copies of the trials whose stair-descent labels say walk: no W-SD/SD-W to tune on."""
    paths = []
    for f in files_in:
        trial = read_trial(f)
        assert trial.mode is not None
        walk, descent = Mode.WALK.code, Mode.STAIR_DESCENT.code
        mode = np.where(trial.mode == descent, walk, trial.mode).astype(np.int8)
        path = out / f.name
        write_trial(replace(trial, mode=mode), path)
        paths.append(path)
    return paths


def test_tune_all_pairs_tunes_what_has_data_and_notes_the_rest(
    subject: list[Path], tmp_path: Path
) -> None:
    trials = _without_descent(subject, tmp_path)
    out = tmp_path / "tuned.json"
    code, stdout, stderr = run("tune", *trials, "--method", "sba", "--out", out, "--json")
    assert code == 0, stderr
    data = json.loads(stdout)
    assert [r["pair"] for r in data["results"]] == ["W-S/S-W", "W-SA/SA-W"]
    (reason,) = data["skipped"].values()
    assert list(data["skipped"]) == ["W-SD/SD-W"]
    assert "none of the trials contains a W-SD ground-truth transition" in reason
    assert f"W-SD/SD-W not tuned: {reason}" in data["notes"]
    tuned = ThresholdSet.from_json(out.read_text())
    assert tuned[Transition.W_SD] == BASE[Transition.W_SD]
    assert tuned[Transition.SD_W] == BASE[Transition.SD_W]

    code, stdout, stderr = run("tune", *trials, "--method", "sba")
    assert code == 0, stderr
    assert "W-SD/SD-W not tuned" in " ".join(stdout.split())  # the table's note, unwrapped

    # The one pair asked for has nothing to tune on: an error, as before.
    code, _, stderr = run("tune", *trials, "--method", "sba", "--pair", "SD")
    assert code == 2
    assert "W-SD/SD-W: none of the trials contains a W-SD" in " ".join(stderr.split())
