"""Read a trial file: decoding, metadata, header and rows (``docs/trial-format.md``).

The values are checked by :mod:`.validate`; this module finds the lines and fields.
"""

from __future__ import annotations

import csv
import os
from pathlib import Path

from ..trial import Trial
from .errors import TrialFormatError
from .samples import build_trial, check_tolerance_argument, samples_problem
from .schema import _KEY_RE, _NUMBER_RE, MIN_SAMPLES, REQUIRED_COLUMNS
from .validate import (
    _check_declared_rate,
    _convert_columns,
    column_names_problem,
    metadata_value_problem,
)


def read_trial(path: str | os.PathLike[str], *, sample_rate_tolerance: float = 0.05) -> Trial:
    """Read and validate a trial CSV file.

    Parameters
    ----------
    path
        The file. It must be UTF-8 text; a byte order mark is tolerated.
    sample_rate_tolerance
        Allowed deviation of every sample interval from the median interval,
        as a fraction of the median interval (see ``docs/trial-format.md``).

    Returns
    -------
    Trial
        The trial, named by ``path``.

    Raises
    ------
    TrialFormatError
        For every problem with the file, including when it cannot be read.
    """
    name = os.fspath(path)
    try:
        data = Path(name).read_bytes()
    except OSError as exc:
        raise TrialFormatError(f"cannot read the file ({exc.strerror or exc})", path=name) from exc
    if data.startswith((b"\xff\xfe", b"\xfe\xff")):
        raise TrialFormatError("the file is UTF-16 text; save it as UTF-8 CSV", path=name)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        before = data[: exc.start].replace(b"\r\n", b"\n").replace(b"\r", b"\n")
        raise TrialFormatError(
            f"the file is not UTF-8 text (byte 0x{data[exc.start]:02x}); save it as UTF-8",
            path=name,
            line=before.count(b"\n") + 1,
        ) from None
    return parse_trial(text, name=name, sample_rate_tolerance=sample_rate_tolerance)


def parse_trial(text: str, *, name: str = "<text>", sample_rate_tolerance: float = 0.05) -> Trial:
    """Parse and validate the text of a trial CSV file.

    Parameters
    ----------
    text
        The whole file. LF, CRLF and CR line endings and a leading BOM are accepted.
    name
        Used as ``Trial.name`` and in error messages.
    sample_rate_tolerance
        See :func:`read_trial`.

    Returns
    -------
    Trial
        The trial.

    Raises
    ------
    TrialFormatError
        For every problem with the text.
    """
    check_tolerance_argument(sample_rate_tolerance)
    text = text.removeprefix("\ufeff").replace("\r\n", "\n").replace("\r", "\n")
    lines = text.split("\n")
    nul = text.find("\x00")
    if nul >= 0:
        raise TrialFormatError(
            "the file contains NUL characters; is it really a CSV text file?",
            path=name,
            line=text.count("\n", 0, nul) + 1,
        )

    metadata, metadata_line, header_index = _parse_preamble(lines, name)
    header_lineno = header_index + 1
    columns = _parse_header(lines[header_index], name, header_lineno)

    # Comprehensions, not a loop with branches: this runs once per sample.
    linenos = [n for n in range(header_lineno + 1, len(lines) + 1) if lines[n - 1].strip()]
    data = [lines[n - 1] for n in linenos]
    comment = next((k for k, line in enumerate(data) if line.lstrip().startswith("#")), None)
    if comment is not None:
        raise TrialFormatError(
            "comment lines are only allowed before the header", path=name, line=linenos[comment]
        )
    rows = [
        line.split(",") if '"' not in line else _split(line, name, n)
        for n, line in zip(linenos, data, strict=True)
    ]

    if not rows:
        raise TrialFormatError(
            "the file has a header but no samples", path=name, line=header_lineno
        )
    for row, lineno in zip(rows, linenos, strict=True):
        if len(row) != len(columns):
            hint = (
                " (decimal commas? use '.' as decimal separator)" if len(row) > len(columns) else ""
            )
            raise TrialFormatError(
                f"the row has {len(row)} fields but the header has {len(columns)}{hint}",
                path=name,
                line=lineno,
            )
    if len(rows) < MIN_SAMPLES:
        raise TrialFormatError(
            f"only {len(rows)} sample; a trial needs at least {MIN_SAMPLES}",
            path=name,
            line=linenos[0],
        )

    texts = dict(zip(columns, zip(*rows, strict=True), strict=True))
    floats, modes, problem = _convert_columns(texts)
    if problem is None:
        problem = samples_problem(floats, texts, linenos, metadata, sample_rate_tolerance)
    if problem is not None:
        raise TrialFormatError(
            problem.message, path=name, line=linenos[problem.row], column=problem.column
        )
    if "sample_rate_hz" in metadata:
        _check_declared_rate(metadata["sample_rate_hz"], floats["time_s"], name, metadata_line)
    return build_trial(floats, modes, metadata, name)


def _parse_preamble(lines: list[str], name: str) -> tuple[dict[str, str], int, int]:
    """Read metadata up to the header; return (metadata, sample_rate_hz line, header index)."""
    metadata: dict[str, str] = {}
    seen_on: dict[str, int] = {}
    for index, line in enumerate(lines):
        stripped = line.strip()
        if not stripped:
            continue
        if not stripped.startswith("#"):
            return metadata, seen_on.get("sample_rate_hz", 0), index
        key, colon, value = stripped[1:].partition(":")
        key, value = key.strip(), value.strip()
        if not colon or not _KEY_RE.fullmatch(key):
            continue  # a plain comment
        lineno = index + 1
        if key in metadata:
            raise TrialFormatError(
                f"metadata key {key!r} appears twice (first on line {seen_on[key]})",
                path=name,
                line=lineno,
            )
        problem = metadata_value_problem(key, value)
        if problem is not None:
            raise TrialFormatError(problem, path=name, line=lineno)
        metadata[key] = value
        seen_on[key] = lineno
    if any(line.strip() for line in lines):
        raise TrialFormatError(
            "no header line: the file has only # lines; expected a header such as "
            + ",".join(REQUIRED_COLUMNS),
            path=name,
        )
    raise TrialFormatError("the file is empty", path=name)


def _split(line: str, name: str, lineno: int) -> list[str]:
    """Split a line that contains double quotes, with CSV quoting rules."""
    try:
        return next(csv.reader([line], strict=True))
    except csv.Error as exc:
        raise TrialFormatError(f"badly quoted field ({exc})", path=name, line=lineno) from None


def _parse_header(line: str, name: str, lineno: int) -> list[str]:
    columns = [
        field.strip() for field in (_split(line, name, lineno) if '"' in line else line.split(","))
    ]
    if all(_NUMBER_RE.fullmatch(c) for c in columns):
        raise TrialFormatError(
            "expected the header naming the columns (such as "
            + ",".join(REQUIRED_COLUMNS)
            + f") but found numbers: {line.strip()!r}",
            path=name,
            line=lineno,
        )

    def delimiter_hint(column: str) -> str:
        if len(columns) == 1 and (";" in column or "\t" in column):
            return "; trial files are comma-separated, not ';' or tab-separated"
        return ""

    problem = column_names_problem(columns, container="the header", hint=delimiter_hint)
    if problem is not None:
        message, column = problem
        raise TrialFormatError(message, path=name, line=lineno, column=column or None)
    return columns
