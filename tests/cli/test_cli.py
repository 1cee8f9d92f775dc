"""The `exotune` command: every command, its JSON contract, and its errors (exit code 2)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

from exotune.cli import app
from exotune.core.trialio import read_trial
from exotune.core.types import TRANSITIONS, Mode, ThresholdSet, Transition

runner = CliRunner()


def run(*args: str | Path) -> tuple[int, str, str]:
    result = runner.invoke(app, [str(a) for a in args])
    return result.exit_code, result.stdout, result.stderr


@pytest.fixture(scope="module")
def cohort(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    code, stdout, stderr = run(
        "simulate",
        "--out",
        out,
        "--subjects",
        "2",
        "--trials",
        "2",
        "--seed",
        "3",
        "--profile",
        "mixed",
        "--json",
    )
    assert code == 0, stderr
    data = json.loads(stdout)
    assert [s["subject"] for s in data["subjects"]] == ["SIM-001", "SIM-002"]
    return out


def trial_files(cohort: Path) -> list[Path]:
    return sorted(cohort.glob("*/trial-*.csv"))


def test_simulate_writes_labelled_simulated_trials(cohort: Path) -> None:
    files = trial_files(cohort)
    assert len(files) == 4
    trial = read_trial(files[0])
    assert trial.metadata["source"] == "simulated"
    assert trial.subject == "SIM-001"
    assert trial.is_labelled
    assert files[0].read_text().startswith("# ")


def test_simulate_table_on_terminal_output(tmp_path: Path) -> None:
    code, stdout, _ = run("simulate", "--out", tmp_path, "--subjects", "1", "--trials", "1")
    assert code == 0
    assert "SIM-001" in stdout
    assert "simulated" in stdout


def test_light_seat_cohort_stands_up_without_a_false_switch(tmp_path: Path) -> None:
    code, stdout, stderr = run(
        "simulate", "--out", tmp_path, "--subjects", "2", "--trials", "1", "--seed", "5",
        "--light-seat", "--json",
    )  # fmt: skip
    assert code == 0, stderr
    assert [s["light_seat"] for s in json.loads(stdout)["subjects"]] == [True, True]
    files = trial_files(tmp_path)
    assert read_trial(files[0]).metadata["habit"] == "light_seat"
    code, stdout, stderr = run("evaluate", *files, "--json")
    assert code == 0, stderr
    data = json.loads(stdout)
    assert data["overall"]["correct"] == data["overall"]["total"] == 2 * 6
    assert [t["false_switches"] for t in data["trials"]] == [[], []]


def test_a_thresholds_file_without_the_mhf_age_bound_gets_the_default(
    cohort: Path, tmp_path: Path
) -> None:
    doc = ThresholdSet.default("ewalk").to_dict()
    del doc["detector"]["icf2_max_mhf_age_s"]  # written before the setting existed
    path = tmp_path / "old.json"
    path.write_text(json.dumps(doc))
    code, stdout, stderr = run("evaluate", *trial_files(cohort), "--thresholds", path, "--json")
    assert code == 0, stderr
    assert json.loads(stdout)["thresholds"]["detector"]["icf2_max_mhf_age_s"] == 1.0


def test_evaluate_json_contract(cohort: Path) -> None:
    code, stdout, stderr = run("evaluate", *trial_files(cohort), "--exo", "ewalk", "--json")
    assert code == 0, stderr
    data = json.loads(stdout)
    assert set(data) == {
        "exo_model",
        "thresholds",
        "window",
        "transitions",
        "overall",
        "labelled_s",
        "false_switches",
        "wrong_mode",
        "confusion_s",
        "delays_s",
        "trials",
    }
    assert data["window"] == {"early_s": 1.0, "late_strides": 1.0}
    assert set(data["false_switches"]) == {"count", "per_min", "by_change"}
    assert set(data["wrong_mode"]["by_mode"]) == {m.value for m in Mode}
    assert len(data["confusion_s"]["rows"]) == 4
    assert sum(map(sum, data["confusion_s"]["rows"])) == pytest.approx(data["labelled_s"])
    assert list(data["transitions"]) == [t.value for t in TRANSITIONS]
    for counts in [*data["transitions"].values(), data["overall"]]:
        assert set(counts) == {"correct", "total", "accuracy"}
    assert data["overall"]["total"] == 4 * 6  # every trial has all six transitions
    trial = data["trials"][0]
    assert set(trial) == {
        "name",
        "window_s",
        "labelled_s",
        "wrong_mode_s",
        "detections",
        "false_switches",
    }
    det = trial["detections"][0]
    assert set(det) == {"transition", "gt_time_s", "detected", "detected_time_s", "delay_s"}
    assert data["thresholds"] == ThresholdSet.default("ewalk").to_dict()


def test_evaluate_table(cohort: Path) -> None:
    code, stdout, _ = run("evaluate", *trial_files(cohort))
    assert code == 0
    text = " ".join(stdout.split())
    n = len(trial_files(cohort))
    # the basis in words, on both tables (issue 20): which set, over how many labelled trials
    assert f"Accuracy of Table I defaults (ewalk) over {n} labelled trials" in text
    assert f"time in a wrong mode of Table I defaults (ewalk) over {n} labelled trials" in text
    assert "overall" in stdout
    assert "W-SD" in stdout
    assert "in a wrong mode" in stdout
    assert "false switches:" in stdout
    assert "detection delay: median" in stdout


def test_evaluate_window_options_change_what_counts(cohort: Path) -> None:
    def detected(*options: str) -> tuple[int, list[float]]:
        code, stdout, stderr = run("evaluate", *trial_files(cohort), *options, "--json")
        assert code == 0, stderr
        data = json.loads(stdout)
        return data["overall"]["correct"], [t["window_s"] for t in data["trials"]]

    default, windows = detected()
    tight, tight_windows = detected("--early-s", "0", "--late-strides", "0.05")
    assert tight_windows == pytest.approx([0.05 * w for w in windows])
    assert tight < default


def test_evaluate_with_thresholds_file(cohort: Path, tmp_path: Path) -> None:
    custom = ThresholdSet.default("ewalk").with_values(
        {Transition.W_SD: 24.0, Transition.SD_W: 0.5}
    )
    path = tmp_path / "th.json"
    path.write_text(custom.to_json())
    code, stdout, _ = run("evaluate", *trial_files(cohort), "--thresholds", path, "--json")
    assert code == 0
    data = json.loads(stdout)
    assert data["thresholds"]["thresholds"]["W-SD"] == 24.0
    assert data["transitions"]["W-SD"]["correct"] == 0  # nobody descends with ICF-2 > 24°


def test_train_json_contract(cohort: Path) -> None:
    code, stdout, stderr = run("train", *trial_files(cohort), "--json")
    assert code == 0, stderr
    data = json.loads(stdout)
    for key in ("exo_model", "method", "thresholds", "positive_stats", "comparison", "untrained"):
        assert key in data
    assert set(data["thresholds"]["thresholds"]) == {t.value for t in TRANSITIONS}
    trained = [t for t in data["comparison"] if data["comparison"][t]]
    assert trained, "at least one transition has a classifier comparison"
    families = [row["classifier"] for row in data["comparison"][trained[0]]]
    assert families == ["LR", "SVM", "KNN", "NB", "RF", "GB"]


def test_train_table(cohort: Path) -> None:
    code, stdout, _ = run("train", *trial_files(cohort))
    assert code == 0
    assert "Population thresholds" in stdout


def test_map_fit_then_apply(cohort: Path, tmp_path: Path) -> None:
    weights = tmp_path / "w.json"
    code, stdout, stderr = run("map", "fit", *trial_files(cohort), "--out", weights, "--json")
    assert code == 0, stderr
    data = json.loads(stdout)
    assert data["rmse_after_deg"] <= data["rmse_before_deg"]
    assert len(json.loads(weights.read_text())["w"]) == 7
    # Typical subjects' angles need no mapping: fitted on the others' cycles it loses
    # detections on each held-out trial, and says so.
    proof = data["proof"]
    assert proof["basis"] == "leave-one-trial-out"
    assert len(proof["trials"]) == len(trial_files(cohort))
    assert proof["offered"] is False
    assert "loses" in proof["reason"]
    out = tmp_path / "mapped"
    code, stdout, stderr = run(
        "map", "apply", trial_files(cohort)[0], "--weights", weights, "--out", out
    )
    assert code == 2
    assert "Not offered: on the evaluation trials it loses" in stderr
    assert "Nothing was written" in stderr
    assert not out.exists()
    code, stdout, stderr = run(
        "map", "apply", trial_files(cohort)[0], "--weights", weights, "--out", out, "--force"
    )
    assert code == 0, stderr
    assert "Not offered" in stdout
    mapped = read_trial(out / "trial-01.csv")
    assert mapped.metadata["mapping"] == "fitted"


def test_map_apply_paper_preset(cohort: Path, tmp_path: Path) -> None:
    args = ("map", "apply", trial_files(cohort)[0], "--preset", "paper", "--out", tmp_path)
    code, stdout, stderr = run(*args, "--json", "--any-exo")
    assert code == 2
    assert "paper Table II" in stderr
    code, stdout, _ = run(*args, "--json", "--force", "--any-exo")
    assert code == 0
    data = json.loads(stdout)
    assert data["weights"]["w"][0] == 5.7
    assert data["weights"]["exo_model"] == "autonomyo"
    assert data["proof"]["offered"] is False
    assert data["proof"]["deltas"]["transitions"]["W-S"]["total"] == 1


def test_demo_json() -> None:
    code, stdout, stderr = run("demo", "--subjects", "2", "--json")
    assert code == 0, stderr
    data = json.loads(stdout)
    assert set(data) == {"typical", "outlier"}
    assert data["typical"]["overall"]["total"] > 0


def test_demo_table_shows_wrong_mode_time_beside_accuracy() -> None:
    code, stdout, stderr = run("demo", "--subjects", "2")
    assert code == 0, stderr
    text = " ".join(stdout.split())
    assert "false switches" in text
    assert text.count("time in a wrong mode") >= 2  # the cohort's column and the totals' row
    assert "over each profile's simulated trials" in text


# --- bad input: one clear line on stderr, exit code 2, nothing on stdout ----------------------


def bad_file(tmp_path: Path, cohort: Path, edit: str) -> Path:
    src = trial_files(cohort)[0].read_text().splitlines()
    header = next(i for i, line in enumerate(src) if not line.startswith("#"))
    if edit == "nan":
        cols = src[header + 5].split(",")
        cols[1] = "nan"
        src[header + 5] = ",".join(cols)
    elif edit == "missing_column":  # drop the grf column entirely
        cols = src[header].split(",")
        drop = cols.index("grf")
        src[header:] = [
            ",".join(c for i, c in enumerate(line.split(",")) if i != drop) for line in src[header:]
        ]
    elif edit == "inf":
        cols = src[header].split(",")
        row = src[header + 6].split(",")
        row[cols.index("grf")] = "inf"
        src[header + 6] = ",".join(row)
    elif edit == "duplicated_time":
        cols = src[header].split(",")
        row = src[header + 9].split(",")
        row[cols.index("time_s")] = src[header + 8].split(",")[cols.index("time_s")]
        src[header + 9] = ",".join(row)
    elif edit == "irregular":
        del src[header + 20 : header + 23]  # three samples dropped: a gap in the sampling
    elif edit == "time_backwards":
        src[header + 3], src[header + 4] = src[header + 4], src[header + 3]
    elif edit == "unknown_mode":
        cols = src[header].split(",")
        row = src[header + 2].split(",")
        row[cols.index("mode")] = "running"
        src[header + 2] = ",".join(row)
    elif edit == "angle_range":
        cols = src[header].split(",")
        row = src[header + 7].split(",")
        row[cols.index("thigh_angle_deg")] = "200"
        src[header + 7] = ",".join(row)
    path = tmp_path / f"{edit}.csv"
    path.write_text("\n".join(src) + "\n")
    return path


@pytest.mark.parametrize(
    ("edit", "needles"),
    [
        ("nan", ["line", "thigh_angle_deg"]),
        ("inf", ["line", "grf"]),
        ("duplicated_time", ["line", "time_s"]),
        ("irregular", ["line", "time_s"]),
        ("missing_column", ["missing", "grf"]),
        ("time_backwards", ["line", "time_s"]),
        ("unknown_mode", ["line", "mode", "running"]),
        ("angle_range", ["line", "thigh_angle_deg", "200"]),
    ],
)
@pytest.mark.parametrize("command", ["evaluate", "train"])
def test_bad_trial_files(
    cohort: Path, tmp_path: Path, command: str, edit: str, needles: list[str]
) -> None:
    path = bad_file(tmp_path, cohort, edit)
    code, stdout, stderr = run(command, path, "--json")
    assert code == 2
    assert stdout == ""
    assert stderr.startswith("error:")
    assert path.name in stderr
    for needle in needles:
        assert needle in stderr
    assert "Traceback" not in stderr


@pytest.mark.parametrize(
    ("args", "needle"),
    [
        (["evaluate", "nope.csv"], "nope.csv"),
        (["evaluate", "{file}", "--exo", "hal"], "--exo must be one of"),
        (["evaluate", "{file}", "--thresholds", "{bad_json}"], "not valid JSON"),
        (["evaluate", "{file}", "--thresholds", "{out_of_omega}"], "outside"),
        (["evaluate", "{unlabelled}"], "no ground-truth"),
        (["evaluate", "{file}", "--early-s", "-1"], "--early-s must be a finite number"),
        (["evaluate", "{file}", "--late-strides", "0"], "--late-strides must be a finite number"),
        (["train", "{file}", "--method", "tree"], "--method must be lr or svm"),
        (["simulate", "--out", "{tmp}", "--profile", "weird"], "--profile must be"),
        (["map", "apply", "{file}", "--out", "{tmp}"], "exactly one of --weights"),
        (["map", "apply", "{file}", "--out", "{tmp}", "--preset", "x"], "unknown --preset"),
        (["map", "apply", "{file}", "--out", "{tmp}", "--weights", "{bad_json}"], "not valid JSON"),
        (["map", "fit", "{file}", "--out", "{tmp}/w.json", "--mode", "swim"], "--mode must be"),
    ],
)
def test_bad_options(cohort: Path, tmp_path: Path, args: list[str], needle: str) -> None:
    bad_json = tmp_path / "bad.json"
    bad_json.write_text("{nope")
    out_of_omega = tmp_path / "omega.json"
    out_of_omega.write_text(
        ThresholdSet.default("ewalk").with_values({Transition.W_SA: 90.0}).to_json()
    )
    src = trial_files(cohort)[0]
    unlabelled = tmp_path / "unlabelled.csv"
    unlabelled.write_text(
        "\n".join(
            ",".join(c for i, c in enumerate(line.split(",")) if i < 3)
            if not line.startswith("#")
            else line
            for line in src.read_text().splitlines()
        )
        + "\n"
    )
    assert read_trial(unlabelled).mode is None
    subst = {
        "{file}": str(src),
        "{bad_json}": str(bad_json),
        "{out_of_omega}": str(out_of_omega),
        "{unlabelled}": str(unlabelled),
        "{tmp}": str(tmp_path),
    }
    argv = []
    for a in args:
        for key, value in subst.items():
            a = a.replace(key, value)
        argv.append(a)
    code, stdout, stderr = run(*argv)
    assert code == 2, stderr
    assert needle in stderr
    assert "Traceback" not in stderr


def test_console_script_runs_as_a_process(cohort: Path) -> None:
    exe = shutil.which("exotune", path=str(Path(sys.executable).parent))
    assert exe, "the exotune console script is installed next to the interpreter"
    proc = subprocess.run(
        [exe, "evaluate", str(trial_files(cohort)[0]), "--json"],
        capture_output=True,
        text=True,
        check=False,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["overall"]["total"] == 6
    proc = subprocess.run(
        [exe, "evaluate", "missing.csv"], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 2
    assert proc.stderr.startswith("error:")


# --- tune ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def descent_outlier(tmp_path_factory: pytest.TempPathFactory) -> list[Path]:
    """One simulated small-step-descent subject, five protocol trials."""
    out = tmp_path_factory.mktemp("outlier")
    code, _, stderr = run(
        "simulate", "--out", out, "--subjects", "1", "--seed", "1", "--profile", "outlier"
    )
    assert code == 0, stderr
    files = sorted(out.glob("SIM-001/trial-*.csv"))
    assert read_trial(files[0]).metadata["outlier_kind"] == "small_step_descent"
    return files


def test_tune_bo_json_contract_and_improvement(descent_outlier: list[Path]) -> None:
    code, stdout, stderr = run(
        "tune",
        *descent_outlier,
        "--method",
        "bo",
        "--pair",
        "W-SD/SD-W",
        "--iterations",
        "12",
        "--json",
    )
    assert code == 0, stderr
    data = json.loads(stdout)
    assert set(data) == {
        "method",
        "pair",
        "thresholds",
        "before",
        "after",
        "evaluations",
        "seconds",
        "best_j",
        "trace",
        "notes",
        "objective",
        "proof",
    }
    assert data["proof"]["basis"] == "evaluation trials"
    assert data["proof"]["offered"] is True, data["proof"]["reason"]
    assert data["proof"]["deltas"]["transitions"]["W-SD"]["delta"] > 0
    assert data["method"] == "bo"
    assert data["pair"] == "W-SD/SD-W"
    assert data["evaluations"] == len(data["trace"]) == 12
    assert set(data["before"]) >= {"transitions", "overall", "false_switches", "trials"}
    before = data["before"]["transitions"]["W-SD"]
    after = data["after"]["transitions"]["W-SD"]
    assert before["total"] == after["total"] == 3  # trials 3-5 are the evaluation set
    assert after["correct"] > before["correct"]
    tuned = ThresholdSet.from_dict(data["thresholds"]).validate()
    default = ThresholdSet.default("ewalk")
    for t in (Transition.W_S, Transition.S_W, Transition.W_SA, Transition.SA_W):
        assert tuned[t] == default[t]  # only the tuned pair changes


def test_tune_all_pairs_with_grid_writes_a_threshold_file(
    descent_outlier: list[Path], tmp_path: Path
) -> None:
    out = tmp_path / "tuned.json"
    code, stdout, stderr = run("tune", *descent_outlier, "--method", "gsa", "--out", out, "--json")
    assert code == 0, stderr
    data = json.loads(stdout)
    assert [r["pair"] for r in data["results"]] == ["W-S/S-W", "W-SA/SA-W", "W-SD/SD-W"]
    assert data["results"][0]["evaluations"] == 13 * 13
    written = ThresholdSet.from_json(out.read_text()).validate()
    assert written.to_dict() == data["thresholds"]
    code, stdout, _ = run("evaluate", *descent_outlier[2:], "--thresholds", out, "--json")
    assert code == 0
    assert json.loads(stdout)["transitions"]["W-SD"]["correct"] == 3


def test_tune_explicit_train_and_eval_and_table(descent_outlier: list[Path]) -> None:
    args = ["tune", "--method", "sba", "--pair", "SD"]
    args += [x for f in descent_outlier[:2] for x in ("--train", str(f))]
    args += [x for f in descent_outlier[2:] for x in ("--eval", str(f))]
    code, stdout, stderr = run(*args)
    assert code == 0, stderr
    assert "SBA on W-SD/SD-W" in stdout


@pytest.mark.parametrize(
    ("extra", "needle"),
    [
        (["--method", "anneal"], "unknown tuning method"),
        (["--pair", "W-X"], "unknown transition pair"),
        (["--iterations", "1", "--pair", "SD"], "warm-start points"),
        (["--thresholds", "{out_of_omega}"], "outside"),
    ],
)
def test_tune_bad_options(
    descent_outlier: list[Path], tmp_path: Path, extra: list[str], needle: str
) -> None:
    out_of_omega = tmp_path / "omega.json"
    out_of_omega.write_text(
        ThresholdSet.default("ewalk").with_values({Transition.SD_W: -3.0}).to_json()
    )
    argv = [a.replace("{out_of_omega}", str(out_of_omega)) for a in extra]
    code, stdout, stderr = run("tune", *descent_outlier, *argv)
    assert code == 2, stderr
    assert stdout == ""
    assert needle in stderr
    assert "Traceback" not in stderr


def test_tune_without_transitions_of_the_pair(descent_outlier: list[Path], tmp_path: Path) -> None:
    # Keep only the first 8 s of each trial: level walking, no transition at all.
    cut = []
    for f in descent_outlier[:3]:
        lines = f.read_text().splitlines()
        header = next(i for i, line in enumerate(lines) if not line.startswith("#"))
        path = tmp_path / f.name
        path.write_text("\n".join(lines[: header + 1 + 800]) + "\n")
        cut.append(path)
    code, _, stderr = run("tune", *cut, "--pair", "SD", "--method", "gsa")
    assert code == 2
    assert "W-SD" in stderr
    code, _, stderr = run("tune", "--pair", "SD")
    assert code == 2
    assert "give the subject's trial files" in stderr


def test_tune_reads_a_file_named_twice_once_and_refuses_train_eval_overlap(
    descent_outlier: list[Path],
) -> None:
    train = [x for f in descent_outlier[:2] for x in ("--train", str(f))]
    code, stdout, stderr = run(
        "tune", *descent_outlier, *train, "--method", "gsa", "--pair", "SD", "--json"
    )
    assert code == 0, stderr
    assert json.loads(stdout)["after"]["transitions"]["W-SD"]["total"] == 3  # trials 3-5 only
    both = ["--train", str(descent_outlier[0]), "--eval", str(descent_outlier[0])]
    code, _, stderr = run("tune", *both, "--method", "gsa", "--pair", "SD")
    assert code == 2
    assert "both a training and an evaluation trial" in stderr


def test_tune_sba_does_not_compound_on_rerun(descent_outlier: list[Path], tmp_path: Path) -> None:
    # The stair-ascent pair: SBA moves it (and does no harm on the training trials); the
    # descent pair's estimate would add false switches there, so it is kept as it was.
    first, second = tmp_path / "1.json", tmp_path / "2.json"
    for base, out in ((None, first), (first, second)):
        extra = [] if base is None else ["--thresholds", str(base)]
        code, _, stderr = run(
            "tune", *descent_outlier, "--method", "sba", "--pair", "SA", *extra, "--out", out
        )
        assert code == 0, stderr
    a = ThresholdSet.from_json(first.read_text())
    b = ThresholdSet.from_json(second.read_text())
    assert a[Transition.SA_W] == pytest.approx(b[Transition.SA_W])  # eq. 5 scales TH_tr, not TH
    assert a[Transition.SA_W] != ThresholdSet.default("ewalk")[Transition.SA_W]


def test_thresholds_file_for_another_exoskeleton_is_refused(cohort: Path, tmp_path: Path) -> None:
    path = tmp_path / "auto.json"
    path.write_text(ThresholdSet.default("autonomyo").to_json())
    code, _, stderr = run("evaluate", trial_files(cohort)[0], "--thresholds", path)
    assert code == 2
    assert "pass --exo autonomyo" in stderr


def test_map_apply_keeps_same_named_trials_apart_and_never_overwrites_inputs(
    cohort: Path, tmp_path: Path
) -> None:
    a, b = trial_files(cohort)[0], trial_files(cohort)[2]  # SIM-001/trial-01, SIM-002/trial-01
    assert a.name == b.name
    out = tmp_path / "mapped"
    code, stdout, stderr = run(
        "map", "apply", a, b, "--preset", "paper", "--out", out, "--json", "--force", "--any-exo"
    )
    assert code == 0, stderr
    assert sorted(json.loads(stdout)["files"]) == [
        str(out / "SIM-001" / a.name),
        str(out / "SIM-002" / b.name),
    ]
    before = a.read_text()
    code, _, stderr = run("map", "apply", a, "--preset", "paper", "--out", a.parent)
    assert code == 2
    assert "refusing to overwrite" in stderr
    assert a.read_text() == before


def test_map_apply_refuses_weights_that_leave_the_angle_range(cohort: Path, tmp_path: Path) -> None:
    weights = tmp_path / "w.json"
    weights.write_text(json.dumps({"w": [300, 1, 0, 0, 0, 0, 0], "source": "bad"}))
    out = tmp_path / "out"
    code, _, stderr = run(
        "map", "apply", trial_files(cohort)[0], "--weights", weights, "--out", out
    )
    assert code == 2
    assert "outside [-90, 180]" in stderr
    assert not out.exists() or not any(out.iterdir())


def test_help_lists_what_to_run_first_and_flags_take_no_value() -> None:
    """Issue 20 #11: `--help <bool>` read as if flags took values; serve and demo were buried."""
    code, stdout, _ = run("--help")
    assert code == 0
    assert "<bool>" not in stdout
    panels = [line.strip("╭─ ").split(" ─")[0] for line in stdout.splitlines() if "╭─" in line]
    assert panels == [
        "Options",
        "Start here",
        "Data: trials, subjects, reports",
        "Thresholds and tuning",
        "Devices",
        "Administration",
    ]
    start = stdout.index("Start here")
    assert stdout.index("serve", start) < stdout.index("demo", start) < stdout.index("Data:")
    for command in (("device", "simulate"), ("device", "run"), ("evaluate",)):
        code, stdout, _ = run(*command, "--help")
        assert code == 0, command
        assert "<bool>" not in stdout, command
    code, stdout, _ = run("device", "simulate", "--help")
    assert "<float" in stdout  # options that take a value still show its type
