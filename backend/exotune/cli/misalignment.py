"""``exotune map fit|apply``: the misalignment mapping (paper eqs. 1-4) on trial files.

``fit`` learns the weights from measured cycles against a normative reference curve;
``apply`` writes copies of trials with the thigh angle corrected. No database.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated, Any, Literal, cast

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from ..core import trialio
from ..core.events import EventKind
from ..core.misalignment import (
    PAPER_TABLE_II,
    MisalignmentWeights,
    apply_misalignment,
    fit_misalignment,
    reference_cycle,
)
from ..core.pipeline import process_trial
from ..core.trial import Trial
from ..core.trialio import THIGH_ANGLE_RANGE_DEG
from ..core.types import MODE_CODES, Mode, ThresholdSet
from .common import (
    FilesArg,
    JsonOpt,
    UsageError,
    emit_json,
    jsonable,
    read_trials,
    require_labels,
    stdout,
    user_errors,
)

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
    json_mode: JsonOpt = False,
) -> None:
    """Fit misalignment-mapping weights: measured cycles against a normative reference curve."""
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
        print_mapping_fit(stdout, fit, len(cycles), out_file)


def _cycles_of_mode(trial: Trial, mode: Mode) -> tuple[list[Any], list[float]]:
    """Cut heel-strike-to-heel-strike cycles lying wholly in one ground-truth mode."""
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
        mapped_trials = [
            _mapped(path, trial, weights) for path, trial in zip(files, trials, strict=True)
        ]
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


def _mapped(path: Path, trial: Trial, weights: MisalignmentWeights) -> Trial:
    """A copy of the trial with its thigh angle mapped; UsageError if it leaves the valid range."""
    mapped = apply_misalignment(trial.thigh_angle_deg, trial.sample_rate_hz, weights)
    low, high = THIGH_ANGLE_RANGE_DEG
    if not np.all(np.isfinite(mapped)) or mapped.min() < low or mapped.max() > high:
        raise UsageError(
            f"{path}: the mapped thigh angle reaches {mapped.min():.1f}…{mapped.max():.1f}"
            f" deg, outside [{low:g}, {high:g}]; these weights do not fit this trial "
            "(nothing was written)"
        )
    meta = dict(trial.metadata) | {"mapping": weights.source}
    return Trial(
        trial.time_s,
        mapped,
        trial.grf,
        mode=trial.mode,
        thigh_velocity_deg_s=None,
        fsm_mode=trial.fsm_mode,
        metadata=meta,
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
