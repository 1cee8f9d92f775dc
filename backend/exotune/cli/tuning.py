"""``exotune tune``: one subject's threshold pairs, tuned on its trial files (no database).

Statistics-based (sba), Bayesian (bo) or grid (gsa) tuning of one pair or all three; the
tables before → after are printed here, or the JSON document (docs/cli.md).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ..core.types import DEFAULT_OBJECTIVE, Pair, ThresholdSet
from .common import (
    ExoOpt,
    JsonOpt,
    UsageError,
    check_exo,
    emit_json,
    fmt_pct,
    load_thresholds,
    progress,
    read_trials,
    require_labels,
    stdout,
    user_errors,
)

if TYPE_CHECKING:
    from ..core.trial import Trial
    from ..core.tuning import MultiPairResult, PopulationStats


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
    population_file: Annotated[
        Path | None,
        typer.Option(
            "--population",
            help="TH_tr and ICF_tr for SBA, as `exotune train --population-out` writes them "
            "(default: the packaged, simulated statistics).",
        ),
    ] = None,
    iterations: Annotated[int, typer.Option("--iterations", min=1, max=500)] = 30,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    objective: Annotated[
        str,
        typer.Option(
            "--objective", help="strict (default), guarded or paper (Algorithm 2 exactly)."
        ),
    ] = DEFAULT_OBJECTIVE,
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
            population=_read_population(population_file, exo),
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
        if len(pairs) == 1:
            emit_json(results[0][1].to_dict())
        else:
            skipped = {p.value: why for p, why in run.skipped.items()}
            emit_json(
                {
                    "thresholds": thresholds.to_dict(),
                    "proof": run.proof.to_dict() if run.proof is not None else None,
                    "results": [r.to_dict() for _, r in results],
                    "skipped": skipped,
                    "notes": list(run.notes),
                }
            )
    else:
        print_tuning(stdout, results, out_file, notes=run.notes if len(pairs) > 1 else ())
        if len(pairs) > 1 and run.proof is not None:
            stdout.print("[bold]The tuned set as a whole[/]")
            print_verdict(stdout, run.proof)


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
    population: PopulationStats | None,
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
                    population=population,
                )
        except TuningError as exc:  # the message names the pair
            raise UsageError(str(exc)) from None


def _read_population(path: Path | None, exo: str) -> PopulationStats | None:
    """The statistics file of ``--population`` (None: the packaged ones)."""
    if path is None:
        return None
    from ..core.tuning import PopulationStats

    try:
        population = PopulationStats.from_dict(json.loads(path.read_text(encoding="utf-8")))
    except OSError as exc:
        raise UsageError(f"--population: cannot read {path}: {exc.strerror}") from None
    except ValueError as exc:  # JSONDecodeError is a ValueError
        raise UsageError(f"--population: {path} is no population statistics file: {exc}") from None
    if population.exo_model != exo:
        raise UsageError(
            f"--population: {path} describes a {population.exo_model} population; "
            f"pass --exo {population.exo_model} or statistics of {exo}"
        )
    return population


def _parse_pair(text: str) -> Pair:
    try:
        return Pair.parse(text)
    except ValueError as exc:
        raise UsageError(f"--pair: {exc}") from None


def print_tuning(
    console: Console,
    runs: Sequence[tuple[ThresholdSet, Any]],
    out_file: Path | None,
    *,
    notes: Sequence[str] = (),
) -> None:
    """Per tuned pair: thresholds before → after, accuracy before → after, cost; run notes."""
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
        if result.proof is not None and result.before.trials:
            # the basis in words; false switches and wrong-mode time follow in the verdict line
            table.caption = (
                f"accuracy on {len(result.before.trials)} unseen trial(s) ({result.proof.basis})"
            )
        console.print(table)
        for note in result.notes:
            console.print(f"[yellow]note:[/] {escape(note)}")
        if result.proof is not None:
            print_verdict(console, result.proof)
    for note in notes:
        console.print(f"[yellow]note:[/] {escape(note)}")
    if out_file is not None:
        console.print(f"tuned threshold set written to {out_file}")


def print_verdict(console: Console, proof: Any) -> None:
    """The proof on unseen trials: what the user would feel before → after, and the verdict."""
    before, after = proof.before, proof.after
    if before.trials:
        console.print(
            f"on {len(before.trials)} unseen trial(s) ({proof.basis}): false switches "
            f"{before.n_false_switches} → {after.n_false_switches}, "
            f"time in a wrong mode {before.wrong_mode_s:.1f} → {after.wrong_mode_s:.1f} s"
        )
    colour = "green" if proof.offered else "red"
    console.print(f"[{colour}]{escape(proof.reason)}[/]")
    for note in proof.notes:
        console.print(f"[yellow]note:[/] {escape(note)}")
