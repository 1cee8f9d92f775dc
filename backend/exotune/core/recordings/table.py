"""A recorded file's lines and fields: the header, the columns a mapping reads, the data rows.

The first step of :func:`~.read.read_recording`; the values are converted by :mod:`.columns`.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass

from ..trialio import MIN_SAMPLES
from .columns import spec_column
from .mapping import Column, ColumnMapping
from .results import _Collector

_CANDIDATE_DELIMITERS = (",", ";", "\t")


@dataclass(frozen=True, slots=True)
class Table:
    """The complete data rows of a file: their line numbers and the cells of each column read.

    ``cells`` maps the labels ``time``, ``angle``, ``grf`` and ``labels`` (those the mapping
    reads) to the column's texts, one per row.
    """

    linenos: list[int]
    cells: dict[str, list[str]]

    def __len__(self) -> int:
        return len(self.linenos)


def read_table(text: str, mapping: ColumnMapping, leg: str, out: _Collector) -> Table | None:
    """The columns ``mapping`` reads for ``leg``, or None when the file has no usable table.

    Rows too short for a column read are problems and left out; fewer than
    :data:`~exotune.core.trialio.MIN_SAMPLES` complete rows are a problem.
    """
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    header_index = _find_header(lines, mapping)
    if header_index is None:
        out.add(None, None, "the file is empty" if not text.strip() else "the file has no data")
        return None
    delimiter = mapping.delimiter or _sniff(lines[header_index], mapping.decimal)
    try:
        header = _split(lines[header_index], delimiter) if mapping.header else []
    except csv.Error as exc:
        out.add(header_index + 1, None, _csv_problem(exc))
        return None
    wanted = _wanted_columns(mapping, leg)
    index = _resolve_columns(wanted, header, lines[header_index], delimiter, header_index + 1, out)
    if index is None:
        return None
    first_data = header_index + 1 if mapping.header else header_index
    linenos, rows = _rows(lines, first_data, mapping, delimiter, out)
    if not rows:
        out.add(header_index + 1, None, "the file has a header but no samples")
        return None
    shown = {label: spec_column(column) for label, (_key, column) in wanted.items()}
    linenos, rows = _complete_rows(linenos, rows, index, shown, out)
    if len(rows) < MIN_SAMPLES:
        out.add(
            linenos[0] if linenos else None,
            None,
            f"only {len(rows)} complete sample(s); a trial needs at least {MIN_SAMPLES}",
        )
        return None
    return Table(linenos, {label: [row[i] for row in rows] for label, i in index.items()})


def _complete_rows(
    linenos: list[int],
    rows: list[list[str]],
    index: dict[str, int],
    shown: dict[str, str],
    out: _Collector,
) -> tuple[list[int], list[list[str]]]:
    """The rows that hold every column read; each shorter one is a problem."""
    width = max(index.values()) + 1
    keep = [k for k, row in enumerate(rows) if len(row) >= width]
    for k, row in enumerate(rows):
        if len(row) < width:
            short = next(label for label, i in index.items() if i >= len(row))
            out.add(
                linenos[k],
                shown[short],
                f"the row has {len(row)} fields but column {shown[short]} is field "
                f"{index[short] + 1}",
            )
    return [linenos[k] for k in keep], [rows[k] for k in keep]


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
