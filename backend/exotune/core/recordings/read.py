"""Read one recorded file with a column mapping, collecting every problem of the file."""

from __future__ import annotations

import csv
import math

import numpy as np

from ..trial import Trial
from ..trialio import MIN_SAMPLES
from .columns import flags, labels, numbers, spec_column, to_degrees
from .mapping import TIME_UNITS, Column, ColumnMapping
from .results import FileResult, Problem, _Collector, label_count
from .timing import analyse_time, resample_hold, resample_linear, uniform_grid

#: Resampling may make at most this many times the file's samples (a wrong unit, not data).
MAX_RESAMPLE_FACTOR = 20
_CANDIDATE_DELIMITERS = (",", ";", "\t")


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
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    header_index = _find_header(lines, mapping)
    if header_index is None:
        out.add(None, None, "the file is empty" if not text.strip() else "the file has no data")
        return out.result()
    delimiter = mapping.delimiter or _sniff(lines[header_index], mapping.decimal)
    try:
        header = _split(lines[header_index], delimiter) if mapping.header else []
    except csv.Error as exc:
        out.add(header_index + 1, None, _csv_problem(exc))
        return out.result()
    wanted = _wanted_columns(mapping, chosen_leg)
    index = _resolve_columns(wanted, header, lines[header_index], delimiter, header_index + 1, out)
    if index is None:
        return out.result()

    first_data = header_index + 1 if mapping.header else header_index
    linenos, rows = _rows(lines, first_data, mapping, delimiter, out)
    if not rows:
        out.add(header_index + 1, None, "the file has a header but no samples")
        return out.result()
    width = max(index.values()) + 1
    keep = [k for k, row in enumerate(rows) if len(row) >= width]
    shown = {label: spec_column(column) for label, (_key, column) in wanted.items()}
    for k, row in enumerate(rows):
        if len(row) < width:
            short = next(label for label, i in index.items() if i >= len(row))
            out.add(
                linenos[k],
                shown[short],
                f"the row has {len(row)} fields but column {shown[short]} is field "
                f"{index[short] + 1}",
            )
    rows = [rows[k] for k in keep]
    linenos = [linenos[k] for k in keep]
    if len(rows) < MIN_SAMPLES:
        out.add(
            linenos[0] if linenos else None,
            None,
            f"only {len(rows)} complete sample(s); a trial needs at least {MIN_SAMPLES}",
        )
        return out.result()
    cells = {label: [row[i] for row in rows] for label, i in index.items()}

    spec = mapping.angle[chosen_leg]
    raw_angle = numbers(cells["angle"], spec_column(spec.column), linenos, mapping.decimal, out)
    angle = (
        to_degrees(raw_angle, cells["angle"], spec, linenos, out) if raw_angle is not None else None
    )
    load = mapping.grf[chosen_leg]
    if load.loaded_values is None:
        grf = numbers(cells["grf"], spec_column(load.column), linenos, mapping.decimal, out)
    else:
        grf = flags(cells["grf"], load.loaded_values, spec_column(load.column), linenos, out)
    mode = labels(cells["labels"], mapping, linenos, out) if "labels" in cells else None
    if mapping.time_column is not None:
        raw_time = numbers(
            cells["time"], spec_column(mapping.time_column), linenos, mapping.decimal, out
        )
        time_s = raw_time * TIME_UNITS[mapping.time_unit] if raw_time is not None else None
    else:
        rate = mapping.sample_rate_hz or 1.0
        time_s = np.arange(len(rows), dtype=np.float64) / rate
    timing = None
    if time_s is not None:
        timing = analyse_time(
            time_s, tolerance=mapping.tolerance, max_gap_s=mapping.max_gap_s, lines=linenos
        )
        time_label = spec_column(mapping.time_column) if mapping.time_column is not None else None
        for p in timing.problems:
            out.add(linenos[p.row], time_label, p.message)
    detected = timing.sample_rate_hz if timing and math.isfinite(timing.sample_rate_hz) else None
    jitter = timing.jitter if timing and math.isfinite(timing.jitter) else None
    if out.problems or angle is None or grf is None or time_s is None or timing is None:
        return out.result(
            sample_rate_hz=detected, jitter=jitter, samples=len(rows), labels=label_count(mode)
        )

    resampled = mapping.resample_hz is not None or not timing.regular
    duration_s = float(time_s[-1] - time_s[0])
    rate_hz = (mapping.resample_hz or timing.sample_rate_hz) if resampled else 0.0
    with np.errstate(over="ignore"):
        grid_samples = duration_s * rate_hz + 1 if resampled else float(len(time_s))
        mean_rate_hz = (len(time_s) - 1) / duration_s
    if not (math.isfinite(mean_rate_hz) and math.isfinite(grid_samples)) or grid_samples > (
        MAX_RESAMPLE_FACTOR * len(time_s)
    ):
        out.add(
            None,
            None,
            f"resampling {len(time_s)} samples over {duration_s:.6g} s at {rate_hz:.6g} Hz "
            f"would give {grid_samples:.3g} samples, more than {MAX_RESAMPLE_FACTOR} times "
            "as many; check time.unit and time.resample_hz",
        )
        return out.result(sample_rate_hz=detected, jitter=jitter, samples=len(rows))
    if resampled:
        grid = uniform_grid(float(time_s[0]), float(time_s[-1]), rate_hz)
        angle = resample_linear(time_s, angle, grid)
        flag = load.loaded_values is not None
        grf = resample_hold(time_s, grf, grid) if flag else resample_linear(time_s, grf, grid)
        mode = resample_hold(time_s, mode, grid) if mode is not None else None
        time_s = grid
        if len(grid) < MIN_SAMPLES:
            out.add(None, None, f"resampling at {rate_hz:g} Hz leaves {len(grid)} sample(s)")
            return out.result(sample_rate_hz=detected, jitter=jitter, samples=len(grid))
    else:
        rate_hz = mean_rate_hz
    metadata |= {
        "exo_model": metadata.get("exo_model") or mapping.exo_model or exo_model or "",
        "sample_rate_hz": f"{rate_hz:.10g}",
        "leg": chosen_leg,
        # Not the file's name: it may hold a person's name (pseudonymous data only).
        "source": f"imported with mapping {mapping.name}",
    }
    trial = Trial(
        time_s=time_s,
        thigh_angle_deg=angle,
        grf=grf,
        mode=mode,
        metadata={k: v for k, v in metadata.items() if v},
        name=name,
    )
    return FileResult(
        name, trial, (), detected, jitter, resampled, len(trial), label_count(trial.mode)
    )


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


def _csv_problem(exc: csv.Error) -> str:
    if "field limit" in str(exc):
        return (
            f'a field is longer than {csv.field_size_limit()} characters; is a quote (") left open?'
        )
    return f"the line is not valid CSV ({exc})"


def _find_header(lines: list[str], mapping: ColumnMapping) -> int | None:
    """Index of the header line (of the first data line without header), or None."""
    for k in range(mapping.skip_lines, len(lines)):
        stripped = lines[k].strip()
        if stripped and not (mapping.comment and stripped.startswith(mapping.comment)):
            return k
    return None


def _sniff(line: str, decimal: str) -> str:
    """The delimiter of a line: the most frequent of ',', ';' and tab (',' not if decimal)."""
    candidates = [d for d in _CANDIDATE_DELIMITERS if not (d == "," and decimal == ",")]
    counts = {d: line.count(d) for d in candidates}
    best = max(candidates, key=lambda d: counts[d])
    return best if counts[best] else candidates[0]


def _split(line: str, delimiter: str) -> list[str]:
    if '"' not in line:
        return [f.strip() for f in line.split(delimiter)]
    return [f.strip() for f in next(csv.reader([line], delimiter=delimiter), [])]


def _wanted_columns(mapping: ColumnMapping, leg: str) -> dict[str, tuple[str, Column]]:
    """label → (mapping key, column) for every column the import reads."""
    wanted: dict[str, tuple[str, Column]] = {}
    if mapping.time_column is not None:
        wanted["time"] = ("time.column", mapping.time_column)
    wanted["angle"] = (f"angle.{leg}.column", mapping.angle[leg].column)
    wanted["grf"] = (f"grf.{leg}.column", mapping.grf[leg].column)
    if mapping.labels is not None:
        wanted["labels"] = ("labels.column", mapping.labels.column)
    return wanted


def _resolve_columns(
    wanted: dict[str, tuple[str, Column]],
    header: list[str],
    line: str,
    delimiter: str,
    lineno: int,
    out: _Collector,
) -> dict[str, int] | None:
    index: dict[str, int] = {}
    for label, (key, column) in wanted.items():
        if isinstance(column, int):
            index[label] = column - 1
            continue
        if column in header:
            index[label] = header.index(column)
            continue
        shown = ", ".join(repr(h) for h in header[:20]) + (" …" if len(header) > 20 else "")
        hint = ""
        if len(header) == 1 and any(d in line for d in _CANDIDATE_DELIMITERS if d != delimiter):
            other = next(d for d in _CANDIDATE_DELIMITERS if d != delimiter and d in line)
            named = "tab" if other == "\t" else repr(other)
            hint = f"; is the delimiter {named}? (mapping key format.delimiter)"
        out.add(
            lineno,
            str(column),
            f"column {column!r} (mapping key {key}) is not in the header; "
            f"the header has {shown}{hint}",
        )
    return None if len(index) < len(wanted) else index


def _rows(
    lines: list[str], start: int, mapping: ColumnMapping, delimiter: str, out: _Collector
) -> tuple[list[int], list[list[str]]]:
    """Line numbers and fields of the data lines; a line csv cannot split is a problem."""
    comment = mapping.comment
    linenos: list[int] = []
    rows: list[list[str]] = []
    for n in range(start + 1, len(lines) + 1):
        stripped = lines[n - 1].strip()
        if not stripped or (comment and stripped.startswith(comment)):
            continue
        try:
            rows.append(_split(lines[n - 1], delimiter))
        except csv.Error as exc:
            out.add(n, None, _csv_problem(exc))
            continue
        linenos.append(n)
    return linenos, rows
