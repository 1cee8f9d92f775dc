"""``exotune evaluate``, ``train`` and ``tune``: threshold sets on trial files (no database).

``evaluate`` measures one threshold set's recognition accuracy, ``train`` derives population
thresholds, ``tune`` personalizes one subject's; each prints its rich tables here, or its
JSON document (docs/cli.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, cast

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ..core.accuracy import AccuracyReport, report_dict
from ..core.pipeline import evaluate, icf_observations, process_trial
from ..core.training import IcfSamples, train_population
from ..core.trial import Trial
from ..core.types import TRANSITIONS, Pair, ThresholdSet
from .common import (
    ExoOpt,
    FilesArg,
    JsonOpt,
    UsageError,
    check_exo,
    emit_json,
    fmt_pct,
    jsonable,
    progress,
    read_trials,
    require_labels,
    stdout,
    user_errors,
)

if TYPE_CHECKING:
    from ..core.tuning import MultiPairResult


def evaluate_cmd(
    files: FilesArg,
    exo: ExoOpt = "ewalk",
    thresholds_file: Annotated[
        Path | None,
        typer.Option("--thresholds", help="Threshold set JSON (default: paper Table I)."),
    ] = None,
    json_mode: JsonOpt = False,
) -> None:
    """Recognition accuracy per transition of labelled trials (paper eq. 10)."""
    with user_errors():
        exo = check_exo(exo)
        thresholds = load_thresholds(thresholds_file, exo)
        trials = read_trials(files, json_mode)
        require_labels(trials)
        report = evaluate(trials, thresholds)
    if json_mode:
        emit_json({"exo_model": exo, "thresholds": thresholds.to_dict()} | report_dict(report))
    else:
        stdout.print(accuracy_table(report, title=f"Accuracy ({exo}, {len(trials)} trials)"))


def train(
    files: FilesArg,
    exo: ExoOpt = "ewalk",
    method: Annotated[str, typer.Option("--method", help="lr or svm.")] = "lr",
    seed: Annotated[int, typer.Option("--seed")] = 0,
    json_mode: JsonOpt = False,
) -> None:
    """Train population thresholds (LR/SVM) and compare six classifier families."""
    with user_errors():
        exo = check_exo(exo)
        if method not in ("lr", "svm"):
            raise UsageError(f"--method must be lr or svm, got {method!r}")
        trials = read_trials(files, json_mode)
        require_labels(trials)
        defaults = ThresholdSet.default(exo)
        processed = [process_trial(t, defaults) for t in trials]
        samples = {}
        for transition in TRANSITIONS:
            obs = icf_observations(processed, transition)
            samples[transition] = IcfSamples(positives=obs.positives, negatives=obs.negatives)
        result = train_population(
            samples, exo_model=exo, method=cast(Literal["lr", "svm"], method), seed=seed
        )
    if json_mode:
        emit_json(result.to_dict())
    else:
        print_training(stdout, result)


def tune_cmd(
    files: Annotated[
        list[Path] | None,
        typer.Argument(
            help="The subject's trials in protocol order (default split).", show_default=False
        ),
    ] = None,
    method: Annotated[str, typer.Option("--method", help="sba, bo or gsa.")] = "bo",
    pair: Annotated[
        str, typer.Option("--pair", help="W-S/S-W, W-SA/SA-W, W-SD/SD-W or all.")
    ] = "all",
    exo: ExoOpt = "ewalk",
    train_files: Annotated[
        list[Path] | None, typer.Option("--train", help="Training trial (repeat the option).")
    ] = None,
    eval_files: Annotated[
        list[Path] | None, typer.Option("--eval", help="Evaluation trial (repeat the option).")
    ] = None,
    thresholds_file: Annotated[
        Path | None, typer.Option("--thresholds", help="Current thresholds (default: Table I).")
    ] = None,
    iterations: Annotated[int, typer.Option("--iterations", min=1, max=500)] = 30,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    objective: Annotated[
        str, typer.Option("--objective", help="guarded (default) or paper (Algorithm 2 exactly).")
    ] = "guarded",
    out_file: Annotated[
        Path | None, typer.Option("--out", help="Write the tuned threshold set JSON here.")
    ] = None,
    json_mode: JsonOpt = False,
) -> None:
    """Tune threshold pairs of one subject: statistics-based (sba), Bayesian (bo) or grid (gsa)."""
    with user_errors():
        exo = check_exo(exo)
        thresholds = load_thresholds(thresholds_file, exo)
        pairs = list(Pair) if pair.strip().lower() == "all" else [_parse_pair(pair)]
        trials, train, evals = _tuning_trials(files, train_files, eval_files, json_mode)
        run = _tune(
            method,
            pairs,
            trials,
            thresholds,
            train=train,
            evals=evals,
            iterations=iterations,
            seed=seed,
            objective=objective,
            json_mode=json_mode,
        )
        # Each pair's thresholds before are the previous pair's result.
        starts = [run.base_thresholds, *(r.thresholds for r in run.results[:-1])]
        results = list(zip(starts, run.results, strict=True))
        thresholds = run.thresholds
        if out_file is not None:
            out_file.parent.mkdir(parents=True, exist_ok=True)
            out_file.write_text(thresholds.to_json() + "\n", encoding="utf-8")
    if json_mode:
        if len(results) == 1:
            emit_json(results[0][1].to_dict())
        else:
            emit_json(
                {"thresholds": thresholds.to_dict(), "results": [r.to_dict() for _, r in results]}
            )
    else:
        print_tuning(stdout, results, out_file)


def _tuning_trials(
    files: list[Path] | None,
    train_files: list[Path] | None,
    eval_files: list[Path] | None,
    json_mode: bool,
) -> tuple[list[Trial], list[Trial] | None, list[Trial] | None]:
    """The labelled trials to tune on (all of them if no FILES), --train's and --eval's."""
    if not files and not train_files:
        raise UsageError("give the subject's trial files, or --train (and --eval) files")
    # Read every file once, so a file named twice is one trial (the engine refuses a
    # trial that is both a training and an evaluation trial).
    paths = {p.resolve(): p for p in [*(files or []), *(train_files or []), *(eval_files or [])]}
    loaded = dict(zip(paths, read_trials(list(paths.values()), json_mode), strict=True))
    require_labels(list(loaded.values()))
    trials = [loaded[p.resolve()] for p in dict.fromkeys(files or [])]
    train = [loaded[p.resolve()] for p in train_files] if train_files else None
    evals = [loaded[p.resolve()] for p in eval_files] if eval_files else None
    return trials or list(loaded.values()), train, evals


def _tune(
    method: str,
    pairs: list[Pair],
    trials: list[Trial],
    thresholds: ThresholdSet,
    *,
    train: list[Trial] | None,
    evals: list[Trial] | None,
    iterations: int,
    seed: int,
    objective: str,
    json_mode: bool,
) -> MultiPairResult:
    """Run the tuning engine on the pairs with a progress bar per pair; TuningError → UsageError."""
    # Imported on use: the tuning engine loads scikit-optimize, which the other commands
    # (and `exotune --help`) do without.
    from threadpoolctl import threadpool_limits

    from ..core.tuning import TuningError, tune_pairs

    with progress(json_mode) as bar:
        tasks: dict[Pair, Any] = {}

        def tick(p: Pair, prog: Any) -> None:
            if p not in tasks:
                tasks[p] = bar.add_task(f"{method} {p.value}", total=None)
            bar.update(tasks[p], completed=prog.iteration, total=prog.total)

        try:
            # One BLAS thread: the GP is tiny, and OpenBLAS threads on a loaded
            # 2-core machine made BO ~6x slower (docs/benchmarks.md).
            with threadpool_limits(1, "blas"):
                return tune_pairs(
                    method,
                    pairs,
                    trials,
                    thresholds,
                    train=train,
                    eval=evals,
                    iterations=iterations,
                    seed=seed,
                    on_iteration=tick,
                    objective=objective,
                )
        except TuningError as exc:  # the message names the pair
            raise UsageError(str(exc)) from None


def load_thresholds(path: Path | None, exo: str) -> ThresholdSet:
    """The thresholds of --thresholds FILE, or the paper's defaults for the exoskeleton."""
    if path is None:
        return ThresholdSet.default(exo)
    try:
        thresholds = ThresholdSet.from_json(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise UsageError(f"{path}: {exc}") from None
    if thresholds.exo_model != exo:
        raise UsageError(
            f"{path} holds thresholds for {thresholds.exo_model!r} but --exo is {exo!r}; "
            f"pass --exo {thresholds.exo_model}"
        )
    return thresholds.validate()


def _parse_pair(text: str) -> Pair:
    try:
        return Pair.parse(text)
    except ValueError as exc:
        raise UsageError(f"--pair: {exc}") from None


def accuracy_table(report: AccuracyReport, *, title: str) -> Table:
    """Per-transition accuracy with the pooled row."""
    table = Table(title=title)
    table.add_column("transition")
    table.add_column("accuracy", justify="right")
    table.add_column("median delay (s)", justify="right")
    for transition, counts in report.counts().items():
        delays = [
            d.delay_s
            for t in report.trials
            for d in t.detections
            if d.transition is transition and d.delay_s is not None
        ]
        delay = f"{np.median(delays):+.2f}" if delays else "—"
        table.add_row(transition.value, fmt_pct(counts), delay)
    table.add_section()
    table.add_row("[bold]overall[/]", f"[bold]{fmt_pct(report.overall())}[/]", "")
    false = sum(len(t.false_switches) for t in report.trials)
    table.caption = f"{false} FSM switch(es) matched no ground-truth transition"
    return table


def print_training(console: Console, result: Any) -> None:
    """Population thresholds, ICF statistics and the classifier comparison."""
    data = jsonable(result.to_dict())
    console.print(_thresholds_table(data))
    compared = {key: rows for key, rows in data["comparison"].items() if rows}
    if compared:
        console.print(_comparison_table(compared))
    for key, reason in data["untrained"].items():
        console.print(f"[yellow]{key} not trained:[/] {escape(reason)}")
    for warning in data["warnings"]:
        console.print(f"[yellow]warning:[/] {escape(warning)}")


def _thresholds_table(data: dict[str, Any]) -> Table:
    """Per transition: the trained threshold, the default, the ICF statistics and counts."""
    defaults = ThresholdSet.default(data["exo_model"])
    table = Table(title=f"Population thresholds ({data['exo_model']}, {data['method']})")
    for col in (
        "transition",
        "threshold",
        "default",
        "ICF mean ± sd (transition cycles)",
        "n+",
        "n−",
    ):
        table.add_column(col, justify="right" if col != "transition" else "left")
    for t in TRANSITIONS:
        key = t.value
        stats = data["positive_stats"][key]
        counts = data["sample_counts"][key]
        mean, std = stats["mean"], stats["std"]
        ms = f"{mean:.2f} ± {std:.2f}" if mean is not None and std is not None else "—"
        note = " (untrained)" if key in data["untrained"] else ""
        table.add_row(
            key,
            f"{data['thresholds']['thresholds'][key]:.2f}{note}",
            f"{defaults[t]:.2f}",
            ms,
            str(counts["positives"]),
            str(counts["negatives"]),
        )
    return table


def _comparison_table(compared: dict[str, list[dict[str, Any]]]) -> Table:
    """Per classifier family and transition: its 1-D threshold and test accuracy."""
    comp = Table(title="Classifier comparison: 1-D threshold (test accuracy %)")
    comp.add_column("classifier")
    for key in compared:
        comp.add_column(key, justify="right")
    families = [r["classifier"] for r in next(iter(compared.values()))]
    for i, fam in enumerate(families):
        cells = []
        for rows in compared.values():
            r = rows[i]
            thr = "—" if r["threshold"] is None else f"{r['threshold']:.2f}"
            acc = "—" if r["accuracy_pct"] is None else f"{r['accuracy_pct']:.0f}"
            cells.append(f"{thr} ({acc})")
        comp.add_row(fam, *cells)
    return comp


def print_tuning(
    console: Console, runs: Sequence[tuple[ThresholdSet, Any]], out_file: Path | None
) -> None:
    """Per tuned pair: thresholds before → after, accuracy before → after, cost."""
    for base_set, result in runs:
        go, back = result.pair.transitions
        table = Table(
            title=f"{result.method.upper()} on {result.pair.value}: {result.evaluations} "
            f"objective evaluations in {result.seconds:.2f} s, best J {result.best_j:.4g}"
        )
        for col in ("transition", "threshold before", "after", "accuracy before", "after"):
            table.add_column(col, justify="left" if col == "transition" else "right")
        for t in (go, back):
            table.add_row(
                t.value,
                f"{base_set[t]:.2f}",
                f"{result.thresholds[t]:.2f}",
                fmt_pct(result.before.counts()[t]),
                fmt_pct(result.after.counts()[t]),
            )
        console.print(table)
        for note in result.notes:
            console.print(f"[yellow]note:[/] {escape(note)}")
    if out_file is not None:
        console.print(f"tuned threshold set written to {out_file}")
