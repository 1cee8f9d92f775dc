"""``exotune simulate`` and ``exotune demo``: simulated cohorts (for tests and demos, no database).

``simulate`` writes a cohort's labelled trial files; ``demo`` evaluates the default thresholds
on one in memory. Files and tables say the data is simulated.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.table import Table

from ..core.types import TRANSITIONS, ThresholdSet
from .common import (
    ExoOpt,
    JsonOpt,
    UsageError,
    check_exo,
    emit_json,
    fmt_pct,
    progress,
    stdout,
    user_errors,
)

if TYPE_CHECKING:
    from ..core.accuracy import AccuracyReport


def simulate(
    out_dir: Annotated[
        Path, typer.Option("--out", help="Folder to write DIR/<subject>/trial-NN.csv.")
    ],
    subjects: Annotated[int, typer.Option("--subjects", min=1, max=500)] = 10,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    exo: ExoOpt = "ewalk",
    profile: Annotated[
        str, typer.Option("--profile", help="typical, outlier or mixed.")
    ] = "typical",
    sample_rate: Annotated[float, typer.Option("--sample-rate", min=50, max=2000)] = 100.0,
    trials: Annotated[int, typer.Option("--trials", min=1, max=50)] = 5,
    light_seat: Annotated[
        bool,
        typer.Option(
            "--light-seat",
            help="Every subject's seated foot carries 3-6 % of body weight (below the HS "
            "release level); otherwise the same cohort.",
        ),
    ] = False,
    json_mode: JsonOpt = False,
) -> None:
    """Simulate labelled trials of a cohort (for tests and demos; files say 'source: simulated')."""
    # The numeric stack: imported on use (`exotune --help` loads none of it; cli/common.py).
    from ..core import trialio
    from ..core.sim import simulate_cohort

    with user_errors():
        exo = check_exo(exo)
        if profile not in ("typical", "outlier", "mixed"):
            raise UsageError(f"--profile must be typical, outlier or mixed, got {profile!r}")
        written: list[dict[str, Any]] = []
        with progress(json_mode) as bar:
            task = bar.add_task("simulating", total=subjects)
            cohort = simulate_cohort(
                subjects,
                seed=seed,
                exo_model=exo,
                profile=profile,
                sample_rate_hz=sample_rate,
                n_trials=trials,
                on_subject=lambda: bar.advance(task),
                light_seat=light_seat,
            )
        for params, sims in cohort:
            folder = out_dir / params.code
            folder.mkdir(parents=True, exist_ok=True)
            files = []
            for i, sim in enumerate(sims, start=1):
                path = folder / f"trial-{i:02d}.csv"
                trialio.write_trial(sim.trial, path)
                files.append(str(path))
            written.append(
                {
                    "subject": params.code,
                    "profile": sim.trial.metadata.get("profile", profile),
                    "outlier_kind": sim.trial.metadata.get("outlier_kind"),
                    "light_seat": params.light_seat,
                    "files": files,
                }
            )
    if json_mode:
        emit_json({"out": str(out_dir), "exo_model": exo, "seed": seed, "subjects": written})
    else:
        stdout.print(simulate_table(written, out_dir))


def demo(
    exo: ExoOpt = "ewalk",
    subjects: Annotated[int, typer.Option("--subjects", min=2, max=50)] = 6,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    json_mode: JsonOpt = False,
) -> None:
    """Simulate a small cohort and show the default thresholds' accuracy per transition."""
    from ..core.accuracy import AccuracyReport, report_dict  # imported on use, as above
    from ..core.pipeline import evaluate
    from ..core.sim import simulate_cohort

    with user_errors():
        exo = check_exo(exo)
        thresholds = ThresholdSet.default(exo)
        reports: dict[str, Any] = {}
        with progress(json_mode) as bar:
            task = bar.add_task("simulating + evaluating", total=subjects)
            tick: Callable[[], None] = lambda: bar.advance(task)  # noqa: E731
            cohort = simulate_cohort(
                subjects, seed=seed, exo_model=exo, profile="mixed", on_subject=tick
            )
        by_profile: dict[str, list[AccuracyReport]] = {"typical": [], "outlier": []}
        subjects_rows = []
        for params, sims in cohort:
            report = evaluate([s.trial for s in sims], thresholds)
            meta = sims[0].trial.metadata
            profile = meta.get("profile", "typical")
            kind = profile + (f" ({meta['outlier_kind']})" if meta.get("outlier_kind") else "")
            subjects_rows.append((params.code, kind, report))
            by_profile[profile].append(report)
        for name, per_subject in by_profile.items():
            if per_subject:
                reports[name] = AccuracyReport(tuple(t for r in per_subject for t in r.trials))
    if json_mode:
        emit_json({k: report_dict(r, with_trials=False) for k, r in reports.items()})
        return
    print_demo(stdout, reports, subjects_rows, exo)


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


def _wrong_mode(report: AccuracyReport) -> str:
    """Time in a wrong mode over the report's trials: '12.3 s (4.1 %)'."""
    labelled = report.labelled_s
    share = f" ({100 * report.wrong_mode_s / labelled:.1f} %)" if labelled > 0 else ""
    return f"{report.wrong_mode_s:.1f} s{share}"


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
    cohort.add_column("time in a wrong mode", justify="right")
    for code, kind, report in subjects:
        false = sum(len(t.false_switches) for t in report.trials)
        cohort.add_row(code, kind, fmt_pct(report.overall()), str(false), _wrong_mode(report))
    console.print(cohort)
    table = Table(
        title="Recognition accuracy with the default thresholds (paper Table I), "
        "over each profile's simulated trials"
    )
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
    table.add_row("time in a wrong mode", *(_wrong_mode(r) for r in reports.values()))
    console.print(table)
    console.print(
        "Outlier subjects are what tuning is for. Try `exotune simulate`, `exotune evaluate` "
        "and `exotune train` on files (see README)."
    )
