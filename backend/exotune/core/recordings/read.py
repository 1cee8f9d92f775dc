"""Read one recorded file with a column mapping, collecting every problem of the file."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..trial import FloatArray, ModeArray, Trial
from ..trialio import MIN_SAMPLES
from .columns import flags, labels, numbers, spec_column, to_degrees
from .mapping import TIME_UNITS, ColumnMapping
from .results import FileResult, Problem, _Collector, label_count
from .table import Table, read_table
from .timing import Timing, analyse_time, resample_hold, resample_linear, uniform_grid

#: Resampling may make at most this many times the file's samples (a wrong unit, not data).
MAX_RESAMPLE_FACTOR = 20


def decode(data: bytes, name: str) -> tuple[str | None, Problem | None]:
    """Decode a file as UTF-8 (a BOM tolerated); a problem names the line of the bad byte."""
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        return None, Problem(name, None, None, "the file is UTF-16 text; save it as UTF-8")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        before = data[: exc.start].replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        return None, Problem(
            name,
            before.count(b"\n") + 1,
            None,
            f"the file is not UTF-8 text (byte 0x{data[exc.start]:02x}); save it as UTF-8",
        )
    if "\x00" in text:
        line = text.count("\n", 0, text.index("\x00")) + 1
        return None, Problem(name, line, None, "the file contains NUL characters; is it text?")
    return text, None


def read_recording(
    data: bytes,
    *,
    name: str,
    mapping: ColumnMapping,
    leg: str | None = None,
    subject: str | None = None,
    exo_model: str | None = None,
    path: str | None = None,
) -> FileResult:
    """Read one recorded file with ``mapping`` into a trial of one leg.

    Parameters
    ----------
    data
        The file's bytes (UTF-8 text).
    name
        The file's name (or path relative to the imported folder), used in problems
        and as the trial's name; ``name_pattern`` is matched against it unless ``path``.
    mapping
        The column mapping.
    leg
        ``left`` or ``right``; default: the mapping's ``leg`` or its only leg.
    subject
        The subject being imported; a file whose name says another subject is a problem.
    exo_model
        The subject's exoskeleton model: the trial's when neither the path nor the mapping
        names one; a file whose path or mapping names another model is a problem.
    path
        What ``name_pattern`` is matched against when more than ``name`` (e.g. the imported
        folder's path before the relative path); never shown or stored.

    Returns
    -------
    FileResult
        The trial when the file has no problem, else None and every problem found.

    Raises
    ------
    MappingError
        When ``leg`` does not fit the mapping (a mistake of the call, not of the file).
    """
    chosen_leg = mapping.pick_leg(leg)
    out = _Collector(name)
    text, problem = decode(data, name)
    if problem is not None or text is None:
        out.problems.append(problem)  # type: ignore[arg-type]
        return out.result()
    metadata = _name_metadata(path or name, mapping, subject, out)
    _check_exo_model(metadata, mapping, exo_model, out)
    table = read_table(text, mapping, chosen_leg, out)
    if table is None:
        return out.result()
    time_s, angle, grf, mode = _convert(table, mapping, chosen_leg, out)
    timing = _check_timing(time_s, mapping, table.linenos, out)
    detected = timing.sample_rate_hz if timing and math.isfinite(timing.sample_rate_hz) else None
    jitter = timing.jitter if timing and math.isfinite(timing.jitter) else None
    if out.problems or angle is None or grf is None or time_s is None or timing is None:
        return out.result(
            sample_rate_hz=detected, jitter=jitter, samples=len(table), labels=label_count(mode)
        )
    resampled = mapping.resample_hz is not None or not timing.regular
    samples, rate_hz, message = _on_grid(
        _Samples(time_s, angle, grf, mode), timing, mapping, chosen_leg, resampled=resampled
    )
    if message is not None:
        out.add(None, None, message)
        return out.result(sample_rate_hz=detected, jitter=jitter, samples=len(samples.time_s))
    metadata |= {
        "exo_model": metadata.get("exo_model") or mapping.exo_model or exo_model or "",
        "sample_rate_hz": f"{rate_hz:.10g}",
        "leg": chosen_leg,
        # Not the file's name: it may hold a person's name (pseudonymous data only).
        "source": f"imported with mapping {mapping.name}",
    }
    trial = Trial(
        time_s=samples.time_s,
        thigh_angle_deg=samples.angle,
        grf=samples.grf,
        mode=samples.mode,
        metadata={k: v for k, v in metadata.items() if v},
        name=name,
    )
    return FileResult(
        name, trial, (), detected, jitter, resampled, len(trial), label_count(trial.mode)
    )


@dataclass(frozen=True, slots=True)
class _Samples:
    """The converted columns of a file whose every value is right."""

    time_s: FloatArray
    angle: FloatArray
    grf: FloatArray
    mode: ModeArray | None


def _convert(
    table: Table, mapping: ColumnMapping, leg: str, out: _Collector
) -> tuple[FloatArray | None, FloatArray | None, FloatArray | None, ModeArray | None]:
    """Time (s), thigh angle (deg), GRF and ground truth of the table; None where a problem."""
    cells, linenos = table.cells, table.linenos
    spec = mapping.angle[leg]
    raw_angle = numbers(cells["angle"], spec_column(spec.column), linenos, mapping.decimal, out)
    angle = (
        to_degrees(raw_angle, cells["angle"], spec, linenos, out) if raw_angle is not None else None
    )
    load = mapping.grf[leg]
    if load.loaded_values is None:
        grf = numbers(cells["grf"], spec_column(load.column), linenos, mapping.decimal, out)
    else:
        grf = flags(cells["grf"], load.loaded_values, spec_column(load.column), linenos, out)
    mode = labels(cells["labels"], mapping, linenos, out) if "labels" in cells else None
    if mapping.time_column is None:
        rate = mapping.sample_rate_hz or 1.0
        return np.arange(len(table), dtype=np.float64) / rate, angle, grf, mode
    raw_time = numbers(
        cells["time"], spec_column(mapping.time_column), linenos, mapping.decimal, out
    )
    time_s = raw_time * TIME_UNITS[mapping.time_unit] if raw_time is not None else None
    return time_s, angle, grf, mode


def _check_timing(
    time_s: FloatArray | None, mapping: ColumnMapping, linenos: list[int], out: _Collector
) -> Timing | None:
    """Detect the sample rate (:func:`.timing.analyse_time`); its problems are the file's."""
    if time_s is None:
        return None
    timing = analyse_time(
        time_s, tolerance=mapping.tolerance, max_gap_s=mapping.max_gap_s, lines=linenos
    )
    time_label = spec_column(mapping.time_column) if mapping.time_column is not None else None
    for p in timing.problems:
        out.add(linenos[p.row], time_label, p.message)
    return timing


def _on_grid(
    samples: _Samples, timing: Timing, mapping: ColumnMapping, leg: str, *, resampled: bool
) -> tuple[_Samples, float, str | None]:
    """The samples on a regular grid and its rate (Hz), or the problem that stops resampling."""
    time_s = samples.time_s
    if not resampled:
        message = _resampling_problem(time_s, None)
        return samples, (len(time_s) - 1) / float(time_s[-1] - time_s[0]), message
    rate_hz = mapping.resample_hz or timing.sample_rate_hz
    message = _resampling_problem(time_s, rate_hz)
    if message is not None:
        return samples, rate_hz, message
    flag = mapping.grf[leg].loaded_values is not None
    samples = _resample(samples, rate_hz, grf_is_flag=flag)
    if len(samples.time_s) < MIN_SAMPLES:
        message = f"resampling at {rate_hz:g} Hz leaves {len(samples.time_s)} sample(s)"
    return samples, rate_hz, message


def _resampling_problem(time_s: FloatArray, rate_hz: float | None) -> str | None:
    """Refuse a grid (at ``rate_hz``; None: no resampling) far denser than the file."""
    duration_s = float(time_s[-1] - time_s[0])
    with np.errstate(over="ignore"):
        grid_samples = duration_s * rate_hz + 1 if rate_hz is not None else float(len(time_s))
        mean_rate_hz = (len(time_s) - 1) / duration_s
    if (
        math.isfinite(mean_rate_hz)
        and math.isfinite(grid_samples)
        and not grid_samples > MAX_RESAMPLE_FACTOR * len(time_s)
    ):
        return None
    return (
        f"resampling {len(time_s)} samples over {duration_s:.6g} s at "
        f"{0.0 if rate_hz is None else rate_hz:.6g} Hz would give {grid_samples:.3g} samples, "
        f"more than {MAX_RESAMPLE_FACTOR} times as many; check time.unit and time.resample_hz"
    )


def _resample(samples: _Samples, rate_hz: float, *, grf_is_flag: bool) -> _Samples:
    """The samples on a uniform grid: θ and GRF linear (a loaded flag held), modes held."""
    time_s = samples.time_s
    grid = uniform_grid(float(time_s[0]), float(time_s[-1]), rate_hz)
    grf = (
        resample_hold(time_s, samples.grf, grid)
        if grf_is_flag
        else resample_linear(time_s, samples.grf, grid)
    )
    mode = resample_hold(time_s, samples.mode, grid) if samples.mode is not None else None
    return _Samples(grid, resample_linear(time_s, samples.angle, grid), grf, mode)


def _name_metadata(
    name: str, mapping: ColumnMapping, subject: str | None, out: _Collector
) -> dict[str, str]:
    metadata: dict[str, str] = {"subject": subject or ""}
    if mapping.name_pattern is None:
        return metadata
    found = mapping.name_pattern.search(name.replace("\\", "/"))
    if found is None:
        out.add(
            None,
            None,
            f"the file name does not match name_pattern {mapping.name_pattern.pattern!r}",
        )
        return metadata
    groups = {k: v for k, v in found.groupdict().items() if v}
    named = groups.get("subject")
    if named and subject and named != subject:
        out.add(
            None,
            None,
            f"the file is of subject {named!r} (from its name) but the import is for "
            f"subject {subject!r}",
        )
    metadata["subject"] = subject or named or ""
    # Only the subject code and the exoskeleton are kept: other groups (a ``trial`` part of the
    # name) may hold a person's name, and a trial is "trial N" of its session anyway.
    if "exo_model" in groups:
        metadata["exo_model"] = groups["exo_model"].lower()
    return metadata


def _check_exo_model(
    metadata: dict[str, str], mapping: ColumnMapping, exo_model: str | None, out: _Collector
) -> None:
    """A file of another exoskeleton than the subject's is a problem (other thresholds)."""
    named, where = metadata.get("exo_model"), "from its path"
    if not named and mapping.exo_model:
        named, where = mapping.exo_model.lower(), "from the mapping's exo_model"
    if named and exo_model and named != exo_model.lower():
        out.add(
            None,
            None,
            f"the file is of exoskeleton {named!r} ({where}) but the subject's exoskeleton "
            f"is {exo_model!r}",
        )
