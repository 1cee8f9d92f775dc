"""``exotune map fit|apply``: the misalignment mapping (paper eqs. 1-4) on trial files.

``fit`` learns the weights from measured cycles against a normative reference curve;
``apply`` writes copies of trials with the thigh angle corrected. No database. Both judge the
mapping on labelled trials it was not fitted on, with the figures of tuning
(:mod:`exotune.core.misalignment.proof`); ``apply`` writes nothing when the mapping is not
offered there, unless ``--force``, nor with weights fitted on another exoskeleton than the
trials' (the paper's Table II is autonomyo's), unless ``--any-exo``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, cast

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from ..core.types import Mode, ThresholdSet
from .common import (
    ExoOpt,
    FilesArg,
    JsonOpt,
    UsageError,
    check_exo,
    emit_json,
    jsonable,
    read_trials,
    require_labels,
    stderr,
    stdout,
    user_errors,
)
from .tuning import print_verdict

if TYPE_CHECKING:
    from ..core.misalignment import MisalignmentWeights
    from ..core.trial import Trial
    from ..core.verdict import Verdict

map_app = typer.Typer(help="Misalignment mapping (paper eqs. 1-4): fit weights, apply them.")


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
    exo: ExoOpt = "ewalk",
    json_mode: JsonOpt = False,
) -> None:
    """Fit misalignment-mapping weights, and judge them on trials they were not fitted on."""
    # The numeric stack: imported on use (`exotune --help` loads none of it; cli/common.py).
    from ..core.misalignment import MisalignmentError, reference_cycle
    from ..core.misalignment.proof import cross_validate_fit, fit_on_trials

    with user_errors():
        exo = check_exo(exo)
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
        fitted_on = _fitted_exo(files, trials, exo)
        try:
            fit, n_cycles = fit_on_trials(trials, gt_mode, ref)
        except MisalignmentError as exc:
            raise UsageError(str(exc)) from None
        weights = replace(fit.weights, exo_model=fitted_on)
        proof = cross_validate_fit(trials, gt_mode, ref, ThresholdSet.default(exo))
        out_file.parent.mkdir(parents=True, exist_ok=True)
        out_file.write_text(json.dumps(weights.to_dict(), indent=2) + "\n", encoding="utf-8")
    if json_mode:
        emit_json(
            fit.to_dict()
            | {
                "weights": weights.to_dict(),
                "out": str(out_file),
                "cycles": n_cycles,
                "proof": proof.to_dict(),
            }
        )
    else:
        print_mapping_fit(stdout, fit, n_cycles, out_file)
        print_verdict(stdout, proof)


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
    exo: ExoOpt = "ewalk",
    force: Annotated[
        bool,
        typer.Option(
            "--force", help="Write the mapped trials even when the mapping is not offered."
        ),
    ] = False,
    any_exo: Annotated[
        bool,
        typer.Option(
            "--any-exo",
            help="Apply weights fitted on another exoskeleton than the trials' (with a warning).",
        ),
    ] = False,
    json_mode: JsonOpt = False,
) -> None:
    """Write copies of trials with the thigh angle corrected — only if it does no harm there."""
    from ..core import trialio  # imported on use, as in map_fit

    with user_errors():
        exo = check_exo(exo)
        weights = _weights(weights_file, preset)
        trials = read_trials(files, json_mode)
        targets = _mapped_paths(files, out_dir)
        warnings = _other_exo(files, trials, weights, exo, allowed=any_exo)
        mapped_trials = [
            _mapped(path, trial, weights) for path, trial in zip(files, trials, strict=True)
        ]
        proof = _judge(trials, weights, exo)
        if proof is not None and not proof.offered and not force:
            raise UsageError(
                f"the mapping ({weights.source}): {proof.reason} Nothing was written; "
                "--force writes the mapped trials anyway."
            )
        written = []
        for target, new in zip(targets, mapped_trials, strict=True):
            target.parent.mkdir(parents=True, exist_ok=True)
            trialio.write_trial(new, target)
            written.append(str(target))
    if json_mode:
        emit_json(
            {
                "weights": weights.to_dict(),
                "files": written,
                "proof": proof.to_dict() if proof is not None else None,
                "warnings": warnings,
            }
        )
    else:
        for warning in warnings:
            stderr.print(
                f"[bold yellow]warning:[/] {escape(warning)}", highlight=False, soft_wrap=True
            )
        if proof is not None:
            print_verdict(stdout, proof)
        else:
            stdout.print("[yellow]not judged:[/] the trials have no labels to judge the mapping on")
        stdout.print(
            f"wrote {len(written)} mapped trial(s) to {out_dir} (weights: {weights.source})"
        )


def _exo_of(trial: Trial, exo: str) -> str:
    """The trial's exoskeleton: its metadata's, else ``--exo``."""
    return trial.exo_model or exo


def _fitted_exo(files: Sequence[Path], trials: Sequence[Trial], exo: str) -> str:
    """The one exoskeleton of the trials a mapping is fitted on (a usage error if several)."""
    models = {_exo_of(t, exo) for t in trials}
    if len(models) > 1:
        per_file = ", ".join(f"{p}: {_exo_of(t, exo)}" for p, t in zip(files, trials, strict=True))
        raise UsageError(
            f"the trials are of several exoskeletons ({per_file}); a mapping is fitted on one "
            "exoskeleton's trials"
        )
    return models.pop()


def _other_exo(
    files: Sequence[Path],
    trials: Sequence[Trial],
    weights: MisalignmentWeights,
    exo: str,
    *,
    allowed: bool,
) -> list[str]:
    """Refuse weights fitted on another exoskeleton than the trials' (``--any-exo``: warn)."""
    others = [
        (path, _exo_of(t, exo))
        for path, t in zip(files, trials, strict=True)
        if weights.exo_model is not None and _exo_of(t, exo) != weights.exo_model
    ]
    if not others:
        return []
    models = sorted({model for _, model in others})
    named = f"{others[0][0]}" + (f" and {len(others) - 1} more" if len(others) > 1 else "")
    problem = (
        f"the weights ({weights.source}) were fitted on {weights.exo_model}, but the trials "
        f"are {' and '.join(models)}'s ({named}): a mapping learns how one exoskeleton's "
        "sensor sits on the thigh and does not carry over to another"
    )
    if not allowed:
        raise UsageError(
            f"{problem}. Nothing was written; fit weights on these trials with `exotune map "
            "fit`, or give --any-exo to apply them anyway."
        )
    return [f"{problem} (applied anyway: --any-exo)"]


def _judge(trials: list[Trial], weights: MisalignmentWeights, exo: str) -> Verdict | None:
    """The mapping judged on the labelled trials with the defaults of ``exo`` (None: unlabelled)."""
    from ..core.misalignment.proof import judge_weights

    if not all(t.is_labelled for t in trials):
        return None
    return judge_weights(trials, weights, ThresholdSet.default(exo))


def _mapped(path: Path, trial: Trial, weights: MisalignmentWeights) -> Trial:
    """A copy of the trial with its thigh angle mapped; UsageError if it leaves the valid range."""
    from ..core.misalignment import MisalignmentError
    from ..core.misalignment.proof import mapped_trial

    try:
        return mapped_trial(trial, weights)
    except MisalignmentError as exc:
        raise UsageError(f"{path}: {exc} (nothing was written)") from None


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
    from ..core.misalignment import PAPER_TABLE_II, MisalignmentWeights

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
