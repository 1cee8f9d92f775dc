"""Read and write exotune trial CSV files.

The format is documented for researchers in ``docs/trial-format.md``: optional
``# key: value`` metadata lines, a header naming the columns, one row per sample.
Reading validates everything a user can get wrong and reports it as a
:class:`TrialFormatError` that names the file, the line and the column.
"""

from __future__ import annotations

import contextlib
import csv
import difflib
import math
import os
import re
import secrets
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .trial import FloatArray, ModeArray, Trial
from .types import MODES, UNLABELLED

REQUIRED_COLUMNS: tuple[str, ...] = ("time_s", "thigh_angle_deg", "grf")
OPTIONAL_COLUMNS: tuple[str, ...] = ("mode", "thigh_velocity_deg_s", "fsm_mode")
COLUMNS: tuple[str, ...] = REQUIRED_COLUMNS + OPTIONAL_COLUMNS
MODE_COLUMNS: frozenset[str] = frozenset({"mode", "fsm_mode"})
METADATA_KEYS: tuple[str, ...] = ("subject", "exo_model", "sample_rate_hz", "leg", "source")
LEGS: tuple[str, ...] = ("left", "right")
THIGH_ANGLE_RANGE_DEG: tuple[float, float] = (-90.0, 180.0)
#: Largest relative disagreement between ``sample_rate_hz`` and the measured rate.
SAMPLE_RATE_AGREEMENT = 0.01
MIN_SAMPLES = 2
#: Time stamps rounded to at most this fraction of the interval earn a rounding allowance.
ROUNDING_MAX_FRACTION = 0.25

_MODE_NAMES = tuple(m.value for m in MODES)
_MODE_CODE_OF_NAME: dict[str, int] = {m.value: m.code for m in MODES} | {"": UNLABELLED}
_KEY_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_.-]*")
_NUMBER_RE = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_MAX_RESOLUTION_DECIMALS = 9


class TrialFormatError(ValueError):
    """A trial file (or text) is not a valid exotune trial.

    Attributes
    ----------
    path
        File path or name of the text, as given to the reader.
    line
        1-based line number in the file, or None when the problem has no line.
    column
        Column name the problem is in, or None.
    message
        What is wrong, without the location prefix.
    """

    def __init__(
        self, message: str, *, path: str, line: int | None = None, column: str | None = None
    ) -> None:
        self.message = message
        self.path = path
        self.line = line
        self.column = column
        super().__init__(str(self))

    def __str__(self) -> str:
        where = [self.path]
        if self.line is not None:
            where.append(f"line {self.line}")
        if self.column is not None:
            where.append(f"column {self.column}")
        return f"{', '.join(where)}: {self.message}"

    def __reduce__(self) -> tuple[object, ...]:
        return (_restore_error, (type(self), self.message, self.path, self.line, self.column))


def _restore_error(
    cls: type[TrialFormatError], message: str, path: str, line: int | None, column: str | None
) -> TrialFormatError:
    return cls(message, path=path, line=line, column=column)


@dataclass(frozen=True, slots=True)
class _Problem:
    """A problem at one sample, so the earliest one over all columns can be reported."""

    row: int
    column: str | None
    message: str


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
    if not (math.isfinite(sample_rate_tolerance) and sample_rate_tolerance >= 0):
        raise ValueError(f"sample_rate_tolerance must be >= 0, got {sample_rate_tolerance}")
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
        problem = _check_values(floats, texts)
    if problem is None:
        problem = _check_time(floats["time_s"], texts["time_s"], linenos, sample_rate_tolerance)
    if problem is not None:
        raise TrialFormatError(
            problem.message, path=name, line=linenos[problem.row], column=problem.column
        )
    time_s = floats["time_s"]
    if "sample_rate_hz" in metadata:
        _check_declared_rate(metadata["sample_rate_hz"], time_s, name, metadata_line)
    return Trial(
        time_s=time_s,
        thigh_angle_deg=floats["thigh_angle_deg"],
        grf=floats["grf"],
        mode=modes.get("mode"),
        thigh_velocity_deg_s=floats.get("thigh_velocity_deg_s"),
        fsm_mode=modes.get("fsm_mode"),
        metadata=metadata,
        name=name,
    )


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
        if key == "sample_rate_hz":
            rate = float(value) if _NUMBER_RE.fullmatch(value) else math.nan
            if not (math.isfinite(rate) and rate > 0):
                raise TrialFormatError(
                    f"sample_rate_hz must be a positive number of Hz, got {value!r}",
                    path=name,
                    line=lineno,
                )
        elif key == "leg" and value not in LEGS:
            raise TrialFormatError(
                f"leg must be 'left' or 'right', got {value!r}", path=name, line=lineno
            )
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
    allowed = ", ".join(COLUMNS)
    for position, column in enumerate(columns, start=1):
        if not column:
            raise TrialFormatError(
                f"column {position} of the header has no name; allowed columns: {allowed}",
                path=name,
                line=lineno,
            )
        if column not in COLUMNS:
            hint = ""
            if len(columns) == 1 and (";" in column or "\t" in column):
                hint = "; trial files are comma-separated, not ';' or tab-separated"
            elif column.lower() in COLUMNS:
                hint = f"; did you mean {column.lower()!r}? (names are case-sensitive)"
            elif close := difflib.get_close_matches(column, COLUMNS, n=1):
                hint = f"; did you mean {close[0]!r}?"
            raise TrialFormatError(
                f"unknown column {column!r}{hint}; allowed columns: {allowed}",
                path=name,
                line=lineno,
                column=column,
            )
        if columns.index(column) < position - 1:
            raise TrialFormatError(
                f"column {column!r} appears twice in the header "
                f"(columns {columns.index(column) + 1} and {position})",
                path=name,
                line=lineno,
                column=column,
            )
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        raise TrialFormatError(
            f"missing required column(s) {', '.join(missing)}; "
            f"the header must contain {', '.join(REQUIRED_COLUMNS)}",
            path=name,
            line=lineno,
            column=missing[0],
        )
    return columns


def _convert_columns(
    texts: Mapping[str, Sequence[str]],
) -> tuple[dict[str, FloatArray], dict[str, ModeArray], _Problem | None]:
    """Convert every column to floats or mode codes; report the earliest problem."""
    floats: dict[str, FloatArray] = {}
    modes: dict[str, ModeArray] = {}
    problems: list[_Problem] = []
    for column, values in texts.items():
        if column in MODE_COLUMNS:
            codes = [_MODE_CODE_OF_NAME.get(v.strip(), -2) for v in values]
            if -2 in codes:
                row = codes.index(-2)
                problems.append(
                    _Problem(
                        row,
                        column,
                        f"unknown mode {values[row].strip()!r}; allowed: "
                        f"{', '.join(_MODE_NAMES)} (or blank for unlabelled)",
                    )
                )
            else:
                modes[column] = np.array(codes, dtype=np.int8)
            continue
        try:
            if "_" in "".join(values):  # float() accepts '1_000'; a CSV should not
                raise ValueError
            floats[column] = np.array(values, dtype=np.float64)
        except ValueError:
            problems.append(_first_non_number(column, values))
    return floats, modes, min(problems, key=lambda p: p.row, default=None)


def _first_non_number(column: str, values: Sequence[str]) -> _Problem:
    """Find the value numpy refused (the slow path, only run on failure)."""
    for row, value in enumerate(values):
        stripped = value.strip()
        if not stripped:
            return _Problem(row, column, f"empty value; {column} must be a number")
        try:
            if "_" in stripped:
                raise ValueError(stripped)
            np.array([value], dtype=np.float64)
        except ValueError:
            return _Problem(row, column, f"value {stripped!r} is not a number")
    return _Problem(0, column, "the column holds values that are not numbers")  # pragma: no cover


def _check_values(
    floats: Mapping[str, FloatArray], texts: Mapping[str, Sequence[str]]
) -> _Problem | None:
    """Check finiteness of every numeric column and the thigh angle range."""
    problems: list[_Problem] = []
    for column, values in floats.items():
        bad = np.flatnonzero(~np.isfinite(values))
        if len(bad):
            row = int(bad[0])
            problems.append(
                _Problem(
                    row, column, f"value {texts[column][row].strip()!r} is not a finite number"
                )
            )
    low, high = THIGH_ANGLE_RANGE_DEG
    angle = floats["thigh_angle_deg"]
    outside = np.flatnonzero((angle < low) | (angle > high))
    if len(outside):
        row = int(outside[0])
        problems.append(
            _Problem(
                row,
                "thigh_angle_deg",
                f"thigh angle {texts['thigh_angle_deg'][row].strip()} deg is outside the "
                f"plausible range [{low:g}, {high:g}] deg (is it in radians?)",
            )
        )
    return min(problems, key=lambda p: p.row, default=None)


def _time_resolution_s(time_s: FloatArray) -> float:
    """Return the coarsest power-of-ten grid (1 s ... 1 ns) all times lie on, or 0."""
    for decimals in range(_MAX_RESOLUTION_DECIMALS + 1):
        scaled = time_s * 10.0**decimals
        if np.all(np.abs(scaled - np.rint(scaled)) <= 1e-3):
            return float(10.0**-decimals)
    return 0.0


def _rounding_allowance_s(time_s: FloatArray) -> float:
    """Return the extra interval deviation allowed for rounded time stamps.

    Parameters
    ----------
    time_s
        Strictly increasing sample times.

    Returns
    -------
    float
        The time resolution ``q`` of ``time_s`` when ``q`` is at most a quarter
        of the median interval, else 0.

    Notes
    -----
    Time stamps rounded to a resolution ``q`` each err by up to ``q / 2``, so an
    interval errs by up to ``q``: a 60 Hz file with times in ms has intervals
    alternating 0.017/0.016 s, 6 % apart, although the recording was regular.
    A resolution coarser than a quarter interval is not rounding but a grid the
    samples sit on exactly (100 Hz with times in 0.01 s), and earns no allowance.
    """
    dt0 = float(np.median(np.diff(time_s)))
    resolution_s = _time_resolution_s(time_s)
    return resolution_s if resolution_s <= ROUNDING_MAX_FRACTION * dt0 else 0.0


def _check_time(
    time_s: FloatArray, texts: Sequence[str], linenos: list[int], tolerance: float
) -> _Problem | None:
    """Check that time increases strictly and regularly."""
    dt = np.diff(time_s)
    not_increasing = np.flatnonzero(dt <= 0)
    if len(not_increasing):
        row = int(not_increasing[0]) + 1
        now, before = texts[row].strip(), texts[row - 1].strip()
        if dt[row - 1] == 0:
            what = f"time {now} s repeats the time of the previous sample (line {linenos[row - 1]})"
        else:
            what = f"time goes backwards: {now} s after {before} s (line {linenos[row - 1]})"
        return _Problem(row, "time_s", f"{what}; times must be strictly increasing")
    dt0 = float(np.median(dt))
    allowed = tolerance * dt0 + _rounding_allowance_s(time_s)
    irregular = np.flatnonzero(np.abs(dt - dt0) > allowed * (1 + 1e-9))
    if len(irregular):
        row = int(irregular[0]) + 1
        interval = float(dt[row - 1])
        ratio = interval / dt0
        hint = (
            "are samples missing?"
            if ratio >= 1.5
            else "is there an extra sample?"
            if ratio <= 0.5
            else "is the sampling clock irregular?"
        )
        return _Problem(
            row,
            "time_s",
            f"irregular sampling: the interval from the previous sample (line "
            f"{linenos[row - 1]}) is {interval:.6g} s but the median interval is "
            f"{dt0:.6g} s, more than {allowed:.3g} s apart "
            f"(sample_rate_tolerance={tolerance:g}); {hint}",
        )
    return None


def _check_declared_rate(declared: str, time_s: FloatArray, name: str, lineno: int) -> None:
    """Compare ``sample_rate_hz`` with the mean rate over the whole trial."""
    rate_hz = float(declared)
    measured_s = float(time_s[-1] - time_s[0])
    expected_s = (len(time_s) - 1) / rate_hz
    allowed_s = SAMPLE_RATE_AGREEMENT * expected_s + _rounding_allowance_s(time_s)
    if abs(measured_s - expected_s) > allowed_s:
        measured_hz = (len(time_s) - 1) / measured_s
        raise TrialFormatError(
            f"sample_rate_hz is {declared} but the samples are {measured_hz:.4g} Hz "
            f"({len(time_s)} samples over {measured_s:.6g} s), more than "
            f"{SAMPLE_RATE_AGREEMENT:.0%} apart",
            path=name,
            line=lineno,
        )


def format_trial(trial: Trial) -> str:
    """Return the text of the trial file for ``trial``.

    Metadata lines come first (in ``trial.metadata`` order), then the header
    and one row per sample. Floats are written with ``repr``, which reads back
    to the identical float64.

    Raises
    ------
    ValueError
        When the trial cannot be written as a readable file: a metadata key that
        is not a word, a metadata value with a line break, a non-finite number
        or an unknown mode code.
    """
    out: list[str] = []
    for key, value in trial.metadata.items():
        if not _KEY_RE.fullmatch(key):
            raise ValueError(f"metadata key {key!r} must be a word (letters, digits, _ . -)")
        if any(c in value for c in "\r\n\x00"):
            raise ValueError(f"metadata value of {key!r} must be one line, got {value!r}")
        out.append(f"# {key}: {value}".rstrip())

    float_columns: list[tuple[str, FloatArray | None]] = [
        ("time_s", trial.time_s),
        ("thigh_angle_deg", trial.thigh_angle_deg),
        ("grf", trial.grf),
        ("thigh_velocity_deg_s", trial.thigh_velocity_deg_s),
    ]
    names: list[str] = []
    cells: list[list[str]] = []
    for column, values in float_columns:
        if values is None:
            continue
        floats = np.asarray(values, dtype=np.float64)
        if not np.all(np.isfinite(floats)):
            bad = int(np.flatnonzero(~np.isfinite(floats))[0])
            raise ValueError(f"{column}[{bad}] is {floats[bad]}; trial files hold finite numbers")
        names.append(column)
        cells.append([repr(x) for x in floats.tolist()])
    mode_names = np.array([*_MODE_NAMES, ""])  # code -1 indexes the blank
    for column, codes in (("mode", trial.mode), ("fsm_mode", trial.fsm_mode)):
        if codes is None:
            continue
        ints = np.asarray(codes, dtype=np.int64)
        bad_codes = np.flatnonzero((ints < UNLABELLED) | (ints >= len(_MODE_NAMES)))
        if len(bad_codes):
            raise ValueError(f"{column}[{bad_codes[0]}] = {ints[bad_codes[0]]} is not a mode code")
        names.append(column)
        cells.append(mode_names[ints].tolist())
    out.append(",".join(names))
    out.extend(",".join(row) for row in zip(*cells, strict=True))
    return "\n".join(out) + "\n"


def write_trial(trial: Trial, path: str | os.PathLike[str]) -> None:
    """Write ``trial`` to ``path`` atomically (temporary file in the same folder, then rename).

    Raises
    ------
    ValueError
        See :func:`format_trial`.
    OSError
        When the folder is not writable.
    """
    target = os.fspath(path)
    text = format_trial(trial)
    folder, base = os.path.split(os.path.abspath(target))
    temporary = os.path.join(folder, f".{base}.{secrets.token_hex(6)}.tmp")
    fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(temporary)
        raise
