"""``exotune evaluate`` and ``exotune train``: threshold sets on labelled trial files (no database).

``evaluate`` measures one threshold set's recognition accuracy per transition, ``train``
derives population thresholds; each prints its rich tables here, or its JSON document
(docs/cli.md). Tuning one subject's thresholds is :mod:`.tuning`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, cast

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ..core.types import DEFAULT_EARLY_S, DEFAULT_LATE_STRIDES, TRANSITIONS, ThresholdSet
from .common import (
    EarlyOpt,
    ExoOpt,
    FilesArg,
    JsonOpt,
    LateOpt,
    UsageError,
    accuracy_config,
    check_exo,
    emit_json,
    fmt_pct,
    jsonable,
    load_thresholds,
    read_trials,
    require_labels,
    stdout,
    user_errors,
    window_dict,
)

if TYPE_CHECKING:
    from ..core.accuracy import AccuracyReport


def evaluate_cmd(
    files: FilesArg,
    exo: ExoOpt = "ewalk",
    thresholds_file: Annotated[
        Path | None,
        typer.Option("--thresholds", help="Threshold set JSON (default: paper Table I)."),
    ] = None,
    early_s: EarlyOpt = DEFAULT_EARLY_S,
    late_strides: LateOpt = DEFAULT_LATE_STRIDES,
    json_mode: JsonOpt = False,
) -> None:
    """Accuracy per transition (paper eq. 10), false switches and time in a wrong mode."""
    # The numeric stack: imported on use (`exotune --help` loads none of it; cli/common.py).
    from ..core.accuracy import report_dict
    from ..core.pipeline import evaluate

    with user_errors():
        exo = check_exo(exo)
        window = accuracy_config(early_s, late_strides)
        thresholds = load_thresholds(thresholds_file, exo)
        trials = read_trials(files, json_mode)
        require_labels(trials)
        report = evaluate(trials, thresholds, window)
    if json_mode:
        emit_json(
            {"exo_model": exo, "thresholds": thresholds.to_dict(), "window": window_dict(window)}
            | report_dict(report)
        )
    else:
        # The basis in words: which set, over which trials (docs/accuracy.md).
        used = "Table I defaults" if thresholds_file is None else escape(thresholds_file.name)
        basis = f"{used} ({exo}) over {len(trials)} labelled trial{'' if len(trials) == 1 else 's'}"
        stdout.print(accuracy_table(report, title=f"Accuracy of {basis}"))
        stdout.print(
            feel_table(report, title=f"False switches and time in a wrong mode of {basis}")
        )


def train(
    files: FilesArg,
    exo: ExoOpt = "ewalk",
    method: Annotated[str, typer.Option("--method", help="lr or svm.")] = "lr",
    seed: Annotated[int, typer.Option("--seed")] = 0,
    population_out: Annotated[
        Path | None,
        typer.Option(
            "--population-out",
            help="Also write TH_tr and ICF_tr of this run for SBA (`exotune tune --population`).",
        ),
    ] = None,
    json_mode: JsonOpt = False,
) -> None:
    """Train population thresholds (LR/SVM) and compare six classifier families."""
    # Imported on use: the tuning package loads scikit-optimize (see cli/tuning.py).
    from ..core.tuning import population_of_trials, train_on_trials

    with user_errors():
        exo = check_exo(exo)
        if method not in ("lr", "svm"):
            raise UsageError(f"--method must be lr or svm, got {method!r}")
        trials = read_trials(files, json_mode)
        require_labels(trials)
        result = train_on_trials(
            trials, exo_model=exo, method=cast(Literal["lr", "svm"], method), seed=seed
        )
        if population_out is not None:
            stats = population_of_trials(trials, result)
            population_out.parent.mkdir(parents=True, exist_ok=True)
            text = json.dumps(stats.to_dict(), indent=2) + "\n"
            population_out.write_text(text, encoding="utf-8")
    if json_mode:
        emit_json(result.to_dict())
    else:
        print_training(stdout, result)
        if population_out is not None:
            stdout.print(f"population statistics for SBA written to {escape(str(population_out))}")


def accuracy_table(report: AccuracyReport, *, title: str) -> Table:
    """Per-transition accuracy with the pooled row."""
    import numpy as np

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
    return table


def feel_table(
    report: AccuracyReport, *, title: str = "False switches and time in a wrong mode"
) -> Table:
    """What the user feels: false switches, time in a wrong mode per labelled mode, delays."""
    import numpy as np

    table = Table(title=title, caption_justify="left")
    table.add_column("labelled mode")
    table.add_column("labelled", justify="right")
    table.add_column("in a wrong mode", justify="right")
    for mode, (wrong, total) in report.wrong_mode_by_mode().items():
        if total > 0:
            table.add_row(
                mode.value, f"{total:.1f} s", f"{wrong:.1f} s ({100 * wrong / total:.1f} %)"
            )
    table.add_section()
    labelled = report.labelled_s
    share = f" ({100 * report.wrong_mode_s / labelled:.1f} %)" if labelled > 0 else ""
    table.add_row(
        "[bold]all[/]", f"{labelled:.1f} s", f"[bold]{report.wrong_mode_s:.1f} s{share}[/]"
    )
    rate = report.false_switches_per_min
    lines = [
        f"false switches: {report.n_false_switches}"
        + (f" ({rate:.2f} per minute)" if rate == rate else "")
    ]
    lines += [
        f"  {a.value} → {b.value}: {n}" for (a, b), n in report.false_switches_by_change().items()
    ]
    delays = report.delays_s()
    if len(delays):
        median, p90 = np.percentile(delays, [50, 90])
        lines.append(
            f"detection delay: median {median:+.2f} s, p90 {p90:+.2f} s, max {delays.max():+.2f} s"
        )
    table.caption = "\n".join(lines)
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
