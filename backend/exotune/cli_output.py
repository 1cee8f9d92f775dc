"""Rich tables and JSON conversion for the CLI (presentation only, no computation)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from enum import Enum
from pathlib import Path
from typing import Any

import numpy as np
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from .core.accuracy import AccuracyReport, Counts
from .core.types import TRANSITIONS, ThresholdSet


def jsonable(value: Any) -> Any:
    """Convert numpy scalars/arrays, enums and non-finite floats into plain JSON values."""
    if isinstance(value, Mapping):
        return {str(jsonable(k)): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return [jsonable(v) for v in value.tolist()]
    if isinstance(value, Enum):
        return value.value
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def fmt_pct(counts: Counts) -> str:
    """'93.3 % (14/15)' or '—' when there is nothing to count."""
    if not counts.total:
        return "—"
    return f"{counts.accuracy:5.1f} % ({counts.correct}/{counts.total})"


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


def simulate_table(written: Sequence[Mapping[str, Any]], out_dir: Path) -> Table:
    """Summary of a simulate run."""
    table = Table(title=f"Simulated trials in {out_dir} (simulated data, not recordings)")
    table.add_column("subject")
    table.add_column("profile")
    table.add_column("trials", justify="right")
    for row in written:
        kind = row["profile"] + (f" ({row['outlier_kind']})" if row.get("outlier_kind") else "")
        table.add_row(row["subject"], kind, str(len(row["files"])))
    return table


def print_demo(
    console: Console,
    reports: Mapping[str, AccuracyReport],
    subjects: Sequence[tuple[str, str, AccuracyReport]],
    exo: str,
) -> None:
    """The demo's cohort table and accuracy per transition for typical vs outlier subjects."""
    cohort = Table(title=f"Simulated cohort ({exo}) — simulated data, for demonstration")
    cohort.add_column("subject")
    cohort.add_column("profile")
    cohort.add_column("accuracy", justify="right")
    cohort.add_column("false switches", justify="right")
    for code, kind, report in subjects:
        false = sum(len(t.false_switches) for t in report.trials)
        cohort.add_row(code, kind, fmt_pct(report.overall()), str(false))
    console.print(cohort)
    table = Table(title="Recognition accuracy with the default thresholds (paper Table I)")
    table.add_column("transition")
    for name in reports:
        table.add_column(name, justify="right")
    for transition in TRANSITIONS:
        table.add_row(
            transition.value, *(fmt_pct(r.counts()[transition]) for r in reports.values())
        )
    table.add_section()
    table.add_row(
        "[bold]overall[/]", *(f"[bold]{fmt_pct(r.overall())}[/]" for r in reports.values())
    )
    table.add_row(
        "false switches",
        *(str(sum(len(t.false_switches) for t in r.trials)) for r in reports.values()),
    )
    console.print(table)
    console.print(
        "Outlier subjects are what tuning is for. Try `exotune simulate`, `exotune evaluate` "
        "and `exotune train` on files (see README)."
    )


def print_demo_seed(console: Console, seed: Any) -> None:
    """What ``serve --demo`` seeded and the demo accounts to log in with."""
    console.print(seed.message, highlight=False)
    if not seed.accounts:
        return
    table = Table(title="Demo accounts (for the simulated demo data only)")
    table.add_column("role")
    table.add_column("email")
    table.add_column("password")
    for account in seed.accounts:
        table.add_row(account.role, account.email, escape(account.password))
    console.print(table)
    console.print(f"(also in {seed.accounts_file}, readable by you only)", highlight=False)


def print_training(console: Console, result: Any) -> None:
    """Population thresholds, ICF statistics and the classifier comparison."""
    data = jsonable(result.to_dict())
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
    console.print(table)
    compared = {key: rows for key, rows in data["comparison"].items() if rows}
    if compared:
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
        console.print(comp)
    for key, reason in data["untrained"].items():
        console.print(f"[yellow]{key} not trained:[/] {escape(reason)}")
    for warning in data["warnings"]:
        console.print(f"[yellow]warning:[/] {escape(warning)}")


def print_mapping_fit(console: Console, fit: Any, n_cycles: int, out_file: Path) -> None:
    """RMSE and mean MHF before/after the mapping."""
    data = jsonable(fit.to_dict())
    table = Table(title=f"Misalignment mapping fitted on {n_cycles} cycles → {out_file}")
    table.add_column("")
    table.add_column("before", justify="right")
    table.add_column("after", justify="right")
    table.add_column("reference", justify="right")
    table.add_row(
        "RMSE (deg)", f"{data['rmse_before_deg']:.2f}", f"{data['rmse_after_deg']:.2f}", ""
    )
    table.add_row(
        "mean MHF (deg)",
        f"{data['mean_mhf_before_deg']:.2f}",
        f"{data['mean_mhf_after_deg']:.2f}",
        f"{data['mean_mhf_reference_deg']:.2f}",
    )
    console.print(table)
    console.print("weights w0…w6: " + ", ".join(f"{w:.4g}" for w in data["weights"]["w"]))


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
