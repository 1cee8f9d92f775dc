"""Read one recorded file with a column mapping, collecting every problem of the file."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..trial import FloatArray, ModeArray, Trial
from ..trialio import MIN_SAMPLES
from . import checks
from .columns import bridge_missing, flags, labels, numbers, spec_column, to_degrees
from .mapping import ColumnMapping
from .results import FileResult, Problem, _Collector, label_count
from .table import Table, read_table
from .timing import (
    Timing,
    analyse_time,
    duration_problem,
    rate_problem,
    resample_hold,
    resample_linear,
    uniform_grid,
)
from .transforms import METHOD_LEG, UNKNOWN_LEG, LoadColumn, grf_value, time_seconds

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
    body_mass_kg: float | None = None,
    subject_known: bool = True,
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
        ``left``, ``right`` or ``unknown``; default: the mapping's ``leg`` or its only leg.
        A leg of unknown side is imported as the right leg (the method's), its metadata
        ``leg_as_recorded`` is ``unknown``.
    subject
        The subject being imported; a file whose name says another subject is a problem.
    exo_model
        The subject's exoskeleton model: the trial's when neither the path nor the mapping
        names one; a file whose path or mapping names another model is a problem.
    path
        What ``name_pattern`` is matched against when more than ``name`` (e.g. the imported
        folder's path before the relative path); never shown or stored.
    body_mass_kg
        The subject's body mass, for a GRF in ``%BW``; without it such a file is a problem.
    subject_known
        False in a dry run for a subject not yet created: what needs the subject (the body
        mass of ``%BW``) is not checked, and the GRF of ``%BW`` is checked as it is.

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
    load = mapping.grf[chosen_leg]
    mass = _body_mass(load, chosen_leg, body_mass_kg, subject, subject_known, out)
    table = read_table(text, mapping, chosen_leg, out)
    if table is None:
        return out.result()
    time_s, angle, grf, mode = _convert(table, mapping, chosen_leg, out, mass)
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
        "leg": METHOD_LEG if chosen_leg == UNKNOWN_LEG else chosen_leg,
        "leg_as_recorded": UNKNOWN_LEG if chosen_leg == UNKNOWN_LEG else "",
        "grf_unit": _stored_unit(load),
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
        name,
        trial,
        (),
        detected,
        jitter,
        resampled,
        len(trial),
        label_count(trial.mode),
        out.sorted_warnings(),
    )


@dataclass(frozen=True, slots=True)
class _Samples:
    """The converted columns of a file whose every value is right."""

    time_s: FloatArray
    angle: FloatArray
    grf: FloatArray
    mode: ModeArray | None


def _convert(
    table: Table, mapping: ColumnMapping, leg: str, out: _Collector, body_mass_kg: float | None
) -> tuple[FloatArray | None, FloatArray | None, FloatArray | None, ModeArray | None]:
    """Time (s), thigh angle (deg), GRF and ground truth of the table; None where a problem."""
    time_s = _time(table, mapping, out)
    mode = (
        labels(table.cells["labels"], mapping, table.linenos, out)
        if "labels" in table.cells
        else None
    )
    angle = _angle(table, mapping, leg, time_s, out)
    grf = _grf(table, mapping, leg, time_s, out, body_mass_kg)
    return time_s, angle, grf, mode


def _time(table: Table, mapping: ColumnMapping, out: _Collector) -> FloatArray | None:
    """The sample times in seconds (:func:`.transforms.time_seconds`), or None."""
    if mapping.time_column is None:
        rate = mapping.sample_rate_hz or 1.0
        return np.arange(len(table), dtype=np.float64) / rate
    texts = table.cells["time"]
    column = spec_column(mapping.time_column)
    raw = numbers(texts, column, table.linenos, mapping.decimal, out)
    if raw is None:
        return None
    return time_seconds(
        raw, texts, unit=mapping.time_unit, origin=mapping.time_origin, decimal=mapping.decimal
    )


def _channel(
    table: Table,
    label: str,
    column: str,
    time_s: FloatArray | None,
    mapping: ColumnMapping,
    out: _Collector,
) -> FloatArray | None:
    """A numeric channel's values, its NaN runs bridged (or refused) when the times are known."""
    raw = numbers(
        table.cells[label],
        column,
        table.linenos,
        mapping.decimal,
        out,
        allow_nan=time_s is not None,
    )
    if raw is None or time_s is None:
        return raw
    return bridge_missing(raw, time_s, column, table.linenos, mapping.max_gap_s, out)


def _angle(
    table: Table, mapping: ColumnMapping, leg: str, time_s: FloatArray | None, out: _Collector
) -> FloatArray | None:
    """The thigh angle in degrees, and what the checks find in it."""
    spec = mapping.angle[leg]
    column = spec_column(spec.column)
    raw = _channel(table, "angle", column, time_s, mapping, out)
    if raw is None:
        return None
    texts = table.cells["angle"]
    angle = to_degrees(raw, texts, spec, table.linenos, out)
    found = checks.flat(raw, texts) or checks.radians_in_degrees(raw, f"angle.{leg}", spec.unit)
    if found is None and time_s is not None:
        found = checks.stuck(raw, time_s, texts, table.linenos)
    _report(found, column, table.linenos, mapping, out)
    return angle


def _grf(
    table: Table,
    mapping: ColumnMapping,
    leg: str,
    time_s: FloatArray | None,
    out: _Collector,
    body_mass_kg: float | None,
) -> FloatArray | None:
    """The GRF in newtons or sensor units (a loaded flag 0/1), and what the checks find in it."""
    load = mapping.grf[leg]
    column, key = spec_column(load.column), f"grf.{leg}"
    texts = table.cells["grf"]
    if load.loaded_values is not None:
        grf = flags(texts, load.loaded_values, column, table.linenos, out)
        if grf is not None:
            _report(
                checks.grf(grf, key, "", load.sign, flag=True), column, table.linenos, mapping, out
            )
        return grf
    raw = _channel(table, "grf", column, time_s, mapping, out)
    if raw is None:
        return None
    with np.errstate(over="ignore", invalid="ignore"):  # beyond float64: grf_storable's error
        if load.unit == "%BW" and body_mass_kg is None:  # a subject not known yet: in %BW
            unit, grf = "%BW", grf_value(raw, replace(load, unit="raw"))
        else:
            unit, grf = _stored_unit(load), grf_value(raw, load, body_mass_kg)
        found = (
            checks.flat(raw, texts)
            or checks.grf_storable(
                grf,
                key,
                _transform_text(load, key, body_mass_kg),
                body_mass=load.unit == "%BW" and body_mass_kg is not None,
            )
            or checks.grf(grf, key, unit, load.sign)
        )
    if found is None and time_s is not None:
        found = checks.stuck(grf, time_s, texts, table.linenos, resting=float(np.min(grf)))
    _report(found, column, table.linenos, mapping, out)
    return grf


def _transform_text(load: LoadColumn, key: str, body_mass_kg: float | None) -> str:
    """The GRF's transform as the messages show it: ``grf.right.scale = 1e-50, unit N``."""
    parts = [f"{key}.scale = {load.scale:g}"] if load.scale != 1 else []
    parts += [f"{key}.offset = {load.offset:g}"] if load.offset != 0 else []
    unit = f"unit {load.unit}"
    if load.unit == "%BW" and body_mass_kg is not None:
        unit += f" of a body mass of {body_mass_kg:g} kg"
    return ", ".join([*parts, unit])


def _stored_unit(load: LoadColumn) -> str:
    """The unit of the stored GRF: N, the sensor's (raw), or a loaded flag's (0/1)."""
    if load.loaded_values is not None:
        return "flag"
    return "raw" if load.unit == "raw" else "N"


def _report(
    found: checks.Finding | None,
    column: str,
    linenos: list[int],
    mapping: ColumnMapping,
    out: _Collector,
) -> None:
    """A check's finding as the file's problem (error) or warning, unless ignored."""
    if found is None or found.check in mapping.ignore_checks:
        return
    line = linenos[found.row] if found.row is not None else None
    (out.add if found.error else out.warn)(line, column, found.message)


def _body_mass(
    load: LoadColumn,
    leg: str,
    body_mass_kg: float | None,
    subject: str | None,
    subject_known: bool,
    out: _Collector,
) -> float | None:
    """The body mass a GRF in %BW needs; none for a known subject is the file's problem."""
    if load.loaded_values is not None or load.unit != "%BW" or body_mass_kg is not None:
        return body_mass_kg
    if subject_known:
        out.add(
            None,
            spec_column(load.column),
            f"grf.{leg}.unit is '%BW': converting it to newtons needs the subject's body "
            f"mass, and subject {subject or '?'} has none; give it its weight_kg (PATCH "
            "/api/v1/subjects/{id}, or --weight-kg with import-trials --create-subject), or "
            f'use grf.{leg}.unit = "raw" (offline, only the GRF\'s shape matters)',
        )
    return None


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
    if timing.problems:
        return timing
    implausible = duration_problem(time_s, linenos)
    if mapping.time_column is not None:
        implausible = rate_problem(timing.sample_rate_hz, mapping.time_unit) or implausible
    if implausible is not None:
        out.add(None, time_label, implausible)
    elif mapping.time_column is not None:
        _report(checks.rate_drift(time_s, linenos), time_label or "", linenos, mapping, out)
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
