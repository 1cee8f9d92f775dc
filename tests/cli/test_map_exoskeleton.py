"""``exotune map apply`` refuses weights fitted on another exoskeleton than the trials'.

The paper's Table II weights were fitted on autonomyo; applied to eWalk data they cost most
detections (issue 18: 66.7 % → 16.7 %). Unlabelled trials cannot be judged, so nothing but
this check stood between them and the mapping. ``--any-exo`` applies them with a warning.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from typer.testing import CliRunner

from exotune.cli import app
from exotune.core.trialio import read_trial, write_trial

runner = CliRunner()


def run(*args: str | Path) -> tuple[int, str, str]:
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="module")
def trials(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Per exoskeleton, one simulated trial; and an eWalk one without ground truth, and one
    without an ``exo_model`` line."""
    root = tmp_path_factory.mktemp("exo")
    found = {}
    for exo in ("ewalk", "autonomyo"):
        code, _, err = run("simulate", "--out", root / exo, "--subjects", "1", "--trials", "1",
                           "--exo", exo, "--seed", "5")  # fmt: skip
        assert code == 0, err
        (found[exo],) = sorted((root / exo).glob("*/trial-*.csv"))
    for exo in ("ewalk", "autonomyo"):
        labelled = read_trial(found[exo])
        found[f"{exo}-unlabelled"] = root / f"{exo}-unlabelled.csv"
        write_trial(replace(labelled, mode=None), found[f"{exo}-unlabelled"])
    meta = {k: v for k, v in read_trial(found["ewalk"]).metadata.items() if k != "exo_model"}
    found["unknown-unlabelled"] = root / "unknown-unlabelled.csv"
    write_trial(replace(read_trial(found["ewalk"]), mode=None, metadata=meta),
                found["unknown-unlabelled"])  # fmt: skip
    return found


REFUSAL = (
    "error: the weights (paper Table II (autonomyo, 12 W-SA cycles vs literature means)) "
    "were fitted on autonomyo, but the trials are ewalk's ({}): a mapping learns how one "
    "exoskeleton's sensor sits on the thigh and does not carry over to another. Nothing was "
    "written; fit weights on these trials with `exotune map fit`, or give --any-exo to apply "
    "them anyway."
)


@pytest.mark.parametrize("kind", ["ewalk", "ewalk-unlabelled"])
def test_the_paper_preset_on_ewalk_trials_is_refused_even_with_force(
    trials: dict[str, Path], tmp_path: Path, kind: str
) -> None:
    out = tmp_path / "mapped"
    for extra in ([], ["--force"], ["--json"]):
        code, stdout, stderr = run(
            "map", "apply", trials[kind], "--preset", "paper", "--out", out, *extra
        )
        assert (code, stdout) == (2, "")
        assert " ".join(stderr.split()) == REFUSAL.format(trials[kind])
        assert not out.exists()


def test_any_exo_applies_them_with_a_warning(trials: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "mapped"
    files = (trials["ewalk-unlabelled"], trials["unknown-unlabelled"])
    code, stdout, stderr = run("map", "apply", *files, "--preset", "paper", "--out", out,
                               "--any-exo", "--json")  # fmt: skip
    assert code == 0, stderr
    answer = json.loads(stdout)
    (warning,) = answer["warnings"]
    assert warning.startswith("the weights (paper Table II")
    assert f"but the trials are ewalk's ({files[0]} and 1 more)" in warning
    assert warning.endswith("(applied anyway: --any-exo)")
    assert answer["weights"]["exo_model"] == "autonomyo"
    assert len(answer["files"]) == 2
    code, stdout, stderr = run("map", "apply", *files, "--preset", "paper", "--out",
                               tmp_path / "again", "--any-exo")  # fmt: skip
    assert code == 0, stderr
    assert " ".join(stderr.split()).startswith("warning: the weights (paper Table II")
    assert "wrote 2 mapped trial(s)" in stdout


def test_the_paper_preset_on_autonomyo_trials_is_not_refused_for_its_exoskeleton(
    trials: dict[str, Path], tmp_path: Path
) -> None:
    code, stdout, stderr = run("map", "apply", trials["autonomyo-unlabelled"], "--preset",
                               "paper", "--out", tmp_path / "m", "--json")  # fmt: skip
    assert code == 0, stderr
    assert json.loads(stdout)["warnings"] == []
    # A trial without an exo_model line is of --exo's exoskeleton.
    code, stdout, stderr = run("map", "apply", trials["unknown-unlabelled"], "--preset", "paper",
                               "--out", tmp_path / "n", "--exo", "autonomyo")  # fmt: skip
    assert code == 0, stderr
    assert stderr == ""


def test_fitted_weights_carry_the_exoskeleton_they_were_fitted_on(
    trials: dict[str, Path], tmp_path: Path
) -> None:
    weights = tmp_path / "w.json"
    code, stdout, stderr = run("map", "fit", trials["ewalk"], "--out", weights, "--json")
    assert code == 0, stderr
    assert json.loads(weights.read_text())["exo_model"] == "ewalk"
    assert json.loads(stdout)["weights"]["exo_model"] == "ewalk"
    code, _, stderr = run("map", "apply", trials["autonomyo-unlabelled"], "--weights", weights,
                          "--out", tmp_path / "m")  # fmt: skip
    assert code == 2
    assert "were fitted on ewalk, but the trials are autonomyo's" in " ".join(stderr.split())
    # Weights written before they carried an exoskeleton are applied as before.
    old = tmp_path / "old.json"
    old.write_text(json.dumps({k: v for k, v in json.loads(weights.read_text()).items()
                               if k != "exo_model"}))  # fmt: skip
    code, _, stderr = run("map", "apply", trials["autonomyo-unlabelled"], "--weights", old,
                          "--out", tmp_path / "o")  # fmt: skip
    assert code == 0, stderr
    code, _, stderr = run("map", "fit", trials["ewalk"], trials["autonomyo"], "--out",
                          tmp_path / "x.json")  # fmt: skip
    assert code == 2
    assert "the trials are of several exoskeletons" in stderr
