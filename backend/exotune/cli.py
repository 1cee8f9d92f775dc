"""The ``exotune`` command line: simulate, evaluate, train, map, demo.

Every command prints a readable rich table on a terminal, or with ``--json``
one JSON document on stdout (shapes in docs/cli.md). Errors a user can cause
(bad files, bad options) print one ``error: …`` line on stderr and exit 2.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any, Literal, cast

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from . import cli_output as out
from .cli_device import device_app
from .cli_export import export_cmd, export_cohort_cmd, export_trials_cmd, import_cmd
from .cli_import import import_trials_cmd
from .cli_report import report_cmd
from .cli_server import audit_app, users_app, worker
from .core import trialio
from .core.accuracy import AccuracyReport, report_dict
from .core.misalignment import (
    PAPER_TABLE_II,
    MisalignmentError,
    MisalignmentWeights,
    apply_misalignment,
    fit_misalignment,
)
from .core.pipeline import evaluate, icf_observations, process_trial
from .core.sim import simulate_cohort
from .core.training import IcfSamples, TrainingError, train_population
from .core.trial import Trial
from .core.trialio import THIGH_ANGLE_RANGE_DEG
from .core.types import EXO_MODELS, MODE_CODES, TRANSITIONS, Mode, Pair, ThresholdSet

app = typer.Typer(
    help="exotune: personalized locomotion-transition detection for lower-limb exoskeletons.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
map_app = typer.Typer(help="Misalignment mapping (paper eqs. 1-4): fit weights, apply them.")
app.add_typer(map_app, name="map")
db_app = typer.Typer(help="Database schema (Alembic migrations).")
app.add_typer(db_app, name="db")
app.add_typer(users_app, name="users")
app.add_typer(audit_app, name="audit")
app.command("worker")(worker)  # Celery worker for tuning jobs (docs/deployment.md)
app.add_typer(device_app, name="device")
app.command("export")(export_cmd)  # one subject as a zip (docs/cli.md)
app.command("export-trials")(export_trials_cmd)  # trial files (docs/export.md)
app.command("export-cohort")(export_cohort_cmd)
app.command("import")(import_cmd)
app.command("import-trials")(import_trials_cmd)  # recorded trial files (docs/import.md)
app.command("report")(report_cmd)  # one subject's report, PDF or HTML (docs/report.md)

stdout = Console()
stderr = Console(stderr=True)

ExoOpt = Annotated[str, typer.Option("--exo", help=f"Exoskeleton model: {', '.join(EXO_MODELS)}.")]
JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON document on stdout.")]
FilesArg = Annotated[
    list[Path], typer.Argument(help="exotune trial CSV files.", show_default=False)
]


class UsageError(ValueError):
    """A bad option value, reported like a bad file."""


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn errors a user can cause into one stderr line and exit code 2."""
    try:
        yield
    except (
        trialio.TrialFormatError,
        TrainingError,
        MisalignmentError,
        UsageError,
        ValueError,
    ) as exc:
        stderr.print(f"[bold red]error:[/] {escape(str(exc))}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None
    except OSError as exc:
        where = f": {exc.filename}" if exc.filename else ""
        message = escape(f"{exc.strerror or exc}{where}")
        stderr.print(f"[bold red]error:[/] {message}", highlight=False, soft_wrap=True)
        raise typer.Exit(2) from None


def progress(json_mode: bool) -> Progress:
    """A progress bar on stderr, shown only on a terminal and never in --json mode."""
    return Progress(
        TextColumn("[progress.description]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=stderr,
        transient=True,
        disable=json_mode or not stderr.is_terminal,
    )


def emit_json(data: Any) -> None:
    """Write one JSON document to stdout (NaN/inf become null)."""
    sys.stdout.write(json.dumps(out.jsonable(data), indent=2) + "\n")


def check_exo(exo: str) -> str:
    """Validate an --exo value."""
    key = exo.strip().lower()
    if key not in EXO_MODELS:
        raise UsageError(f"--exo must be one of {', '.join(EXO_MODELS)}, got {exo!r}")
    return key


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


def read_trials(files: Sequence[Path], json_mode: bool, label: str = "reading") -> list[Trial]:
    """Read trial files with a progress bar; the first bad file stops with its error."""
    if not files:
        raise UsageError("no trial files given")
    trials = []
    with progress(json_mode) as bar:
        task = bar.add_task(label, total=len(files))
        for path in files:
            trials.append(trialio.read_trial(path))
            bar.advance(task)
    return trials


def require_labels(trials: Sequence[Trial]) -> None:
    """Refuse trials without ground truth where it is needed."""
    unlabelled = [t.name for t in trials if not t.is_labelled]
    if unlabelled:
        raise UsageError(
            "these trials have no ground-truth 'mode' column (or it is blank): "
            + ", ".join(unlabelled)
        )


@app.command()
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
    json_mode: JsonOpt = False,
) -> None:
    """Simulate labelled trials of a cohort (for tests and demos; files say 'source: simulated')."""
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
                    "files": files,
                }
            )
    if json_mode:
        emit_json({"out": str(out_dir), "exo_model": exo, "seed": seed, "subjects": written})
    else:
        stdout.print(out.simulate_table(written, out_dir))


@app.command("evaluate")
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
        stdout.print(out.accuracy_table(report, title=f"Accuracy ({exo}, {len(trials)} trials)"))


@app.command()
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
        out.print_training(stdout, result)


@app.command("tune")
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
    from threadpoolctl import threadpool_limits

    from .core.tuning import TuningError, tune_pairs

    with user_errors():
        exo = check_exo(exo)
        thresholds = load_thresholds(thresholds_file, exo)
        pairs = list(Pair) if pair.strip().lower() == "all" else [_parse_pair(pair)]
        if not files and not train_files:
            raise UsageError("give the subject's trial files, or --train (and --eval) files")
        # Read every file once, so a file named twice is one trial (the engine refuses a
        # trial that is both a training and an evaluation trial).
        paths = {
            p.resolve(): p for p in [*(files or []), *(train_files or []), *(eval_files or [])]
        }
        loaded = dict(zip(paths, read_trials(list(paths.values()), json_mode), strict=True))
        trials = [loaded[p.resolve()] for p in dict.fromkeys(files or [])]
        train = [loaded[p.resolve()] for p in train_files] if train_files else None
        evals = [loaded[p.resolve()] for p in eval_files] if eval_files else None
        require_labels(list(loaded.values()))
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
                    run = tune_pairs(
                        method,
                        pairs,
                        trials or list(loaded.values()),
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
        out.print_tuning(stdout, results, out_file)


def _parse_pair(text: str) -> Pair:
    try:
        return Pair.parse(text)
    except ValueError as exc:
        raise UsageError(f"--pair: {exc}") from None


def _cycles_of_mode(trial: Trial, mode: Mode) -> tuple[list[Any], list[float]]:
    """Cut heel-strike-to-heel-strike cycles lying wholly in one ground-truth mode."""
    from .core.events import EventKind

    processed = process_trial(trial, ThresholdSet.default("ewalk"))
    hs = processed.events.index[processed.events.of_kind(EventKind.HS)]
    cycles, durations = [], []
    code = MODE_CODES[mode]
    assert trial.mode is not None
    for a, b in zip(hs[:-1], hs[1:], strict=True):
        if (trial.mode[a : b + 1] == code).all():
            cycles.append(trial.thigh_angle_deg[a : b + 1])
            durations.append(float(trial.time_s[b] - trial.time_s[a]))
    return cycles, durations


@map_app.command("fit")
def map_fit(
    files: FilesArg,
    out_file: Annotated[Path, typer.Option("--out", help="Where to write the weights JSON.")],
    mode: Annotated[
        str, typer.Option("--mode", help="Ground-truth mode whose cycles are used.")
    ] = "stair_ascent",
    reference: Annotated[
        str, typer.Option("--reference", help="Reference curve: stair_ascent, walk, stair_descent.")
    ] = "stair_ascent",
    json_mode: JsonOpt = False,
) -> None:
    """Fit misalignment-mapping weights: measured cycles against a normative reference curve."""
    from .core.misalignment import reference_cycle

    with user_errors():
        try:
            gt_mode = Mode(mode)
        except ValueError:
            raise UsageError(
                f"--mode must be one of {[m.value for m in Mode]}, got {mode!r}"
            ) from None
        trials = read_trials(files, json_mode)
        require_labels(trials)
        tasks = ("walk", "stair_ascent", "stair_descent")
        if reference not in tasks:
            raise UsageError(f"--reference must be one of {list(tasks)}, got {reference!r}")
        ref = reference_cycle(cast(Literal["walk", "stair_ascent", "stair_descent"], reference))
        cycles, durations = [], []
        for trial in trials:
            c, d = _cycles_of_mode(trial, gt_mode)
            cycles += c
            durations += d
        if not cycles:
            raise UsageError(
                f"no complete heel-strike-to-heel-strike {mode} cycles in these trials"
            )
        fit = fit_misalignment(cycles, ref, cycle_durations_s=durations)
        out_file.parent.mkdir(parents=True, exist_ok=True)
        out_file.write_text(json.dumps(fit.weights.to_dict(), indent=2) + "\n", encoding="utf-8")
    if json_mode:
        emit_json(fit.to_dict() | {"out": str(out_file), "cycles": len(cycles)})
    else:
        out.print_mapping_fit(stdout, fit, len(cycles), out_file)


@map_app.command("apply")
def map_apply(
    files: FilesArg,
    out_dir: Annotated[Path, typer.Option("--out", help="Folder for the mapped trial files.")],
    weights_file: Annotated[
        Path | None, typer.Option("--weights", help="Weights JSON from `map fit`.")
    ] = None,
    preset: Annotated[
        str | None, typer.Option("--preset", help="'paper' for the paper's Table II weights.")
    ] = None,
    json_mode: JsonOpt = False,
) -> None:
    """Write copies of trials with the thigh angle corrected by the mapping."""
    with user_errors():
        weights = _weights(weights_file, preset)
        trials = read_trials(files, json_mode)
        targets = _mapped_paths(files, out_dir)
        mapped_trials = []
        for path, trial in zip(files, trials, strict=True):
            mapped = apply_misalignment(trial.thigh_angle_deg, trial.sample_rate_hz, weights)
            low, high = THIGH_ANGLE_RANGE_DEG
            if not np.all(np.isfinite(mapped)) or mapped.min() < low or mapped.max() > high:
                raise UsageError(
                    f"{path}: the mapped thigh angle reaches {mapped.min():.1f}…{mapped.max():.1f}"
                    f" deg, outside [{low:g}, {high:g}]; these weights do not fit this trial "
                    "(nothing was written)"
                )
            meta = dict(trial.metadata) | {"mapping": weights.source}
            mapped_trials.append(
                Trial(
                    trial.time_s,
                    mapped,
                    trial.grf,
                    mode=trial.mode,
                    thigh_velocity_deg_s=None,
                    fsm_mode=trial.fsm_mode,
                    metadata=meta,
                )
            )
        written = []
        for target, new in zip(targets, mapped_trials, strict=True):
            target.parent.mkdir(parents=True, exist_ok=True)
            trialio.write_trial(new, target)
            written.append(str(target))
    if json_mode:
        emit_json({"weights": weights.to_dict(), "files": written})
    else:
        stdout.print(
            f"wrote {len(written)} mapped trial(s) to {out_dir} (weights: {weights.source})"
        )


def _mapped_paths(files: Sequence[Path], out_dir: Path) -> list[Path]:
    """Output path per input: DIR/name, or DIR/<folder>/name when names clash; never an input."""
    targets = [out_dir / p.name for p in files]
    if len(set(targets)) < len(targets):
        targets = [out_dir / p.parent.name / p.name for p in files]
    if len(set(targets)) < len(targets):
        raise UsageError("several input trials would be written to the same output file")
    inputs = {p.resolve() for p in files}
    clash = [t for t in targets if t.resolve() in inputs]
    if clash:
        raise UsageError(f"refusing to overwrite the input trial {clash[0]}; choose another --out")
    return targets


def _weights(weights_file: Path | None, preset: str | None) -> MisalignmentWeights:
    if (weights_file is None) == (preset is None):
        raise UsageError("give exactly one of --weights FILE or --preset paper")
    if preset is not None:
        if preset != "paper":
            raise UsageError(f"unknown --preset {preset!r}; the only preset is 'paper'")
        return PAPER_TABLE_II
    assert weights_file is not None
    try:
        return MisalignmentWeights.from_dict(json.loads(weights_file.read_text(encoding="utf-8")))
    except json.JSONDecodeError as exc:
        raise UsageError(f"{weights_file}: not valid JSON ({exc})") from None
    except ValueError as exc:
        raise UsageError(f"{weights_file}: {exc}") from None


@app.command()
def demo(
    exo: ExoOpt = "ewalk",
    subjects: Annotated[int, typer.Option("--subjects", min=2, max=50)] = 6,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    json_mode: JsonOpt = False,
) -> None:
    """Simulate a small cohort and show the default thresholds' accuracy per transition."""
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
    out.print_demo(stdout, reports, subjects_rows, exo)


@db_app.command("upgrade")
def db_upgrade() -> None:
    """Bring the schema to the newest migration (EXOTUNE_DATABASE_URL or the embedded default)."""
    from .server.db.engine import make_engine
    from .server.db.migrate import current_revision, upgrade
    from .server.settings import Settings

    with user_errors():
        settings = Settings()
        engine = make_engine(settings)
        upgrade(engine)
        stdout.print(
            f"database {_redacted(settings.effective_database_url)} is at schema "
            f"{current_revision(engine)}"
        )
        engine.dispose()


def _redacted(url: str) -> str:
    """A database URL without its password, for messages."""
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


@app.command()
def serve(
    host: Annotated[
        str | None, typer.Option("--host", help="Default: EXOTUNE_HOST or 127.0.0.1.")
    ] = None,
    port: Annotated[
        int | None, typer.Option("--port", help="Default: EXOTUNE_PORT or 8000.")
    ] = None,
    demo: Annotated[
        bool,
        typer.Option(
            "--demo",
            help="Seed an empty database once with simulated subjects, trials, labels and "
            "demo accounts (their passwords are printed).",
        ),
    ] = False,
) -> None:
    """Run the server (the embedded default upgrades its SQLite schema itself)."""
    import uvicorn

    from .server.app import create_app
    from .server.db.engine import embedded_write_problem
    from .server.observability import configure_logging, uvicorn_log_options
    from .server.settings import Settings

    with user_errors():
        settings = Settings()
        configure_logging(settings.log_format)  # json: before the app logs anything
        if (problem := embedded_write_problem(settings)) is not None:
            raise UsageError(problem)
        if demo:
            _seed_demo(settings)
        application = create_app(settings)
        stdout.print(
            f"exotune serving on http://{host or settings.host}:{port or settings.port} "
            f"(database {_redacted(settings.effective_database_url)})"
        )
    uvicorn.run(
        application,
        host=host or settings.host,
        port=port or settings.port,
        **uvicorn_log_options(settings.log_format),
    )


def _seed_demo(settings: Any) -> None:
    """Seed the demo data (schema upgraded first) and print the demo accounts."""
    from .cli_server import database
    from .server.demo import seed_demo

    with database(settings) as sessions, stdout.status("seeding demo data (simulating subjects)…"):
        seed = seed_demo(settings, sessions)
    out.print_demo_seed(stdout, seed)
