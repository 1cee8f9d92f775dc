"""Trials as Apache Parquet files: the exotune trial columns, typed, with key-value metadata.

The layout is documented for users in ``docs/export.md``. Reading applies the rules of
the trial CSV (``docs/trial-format.md``) with the core's own checks
(:mod:`exotune.core.trialio.validate`, :mod:`exotune.core.trialio.samples`) and reports
problems as the same :class:`~exotune.core.trialio.TrialFormatError`; where the CSV names
a line, a Parquet message names the *row*: the 1-based index of the sample.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from types import MappingProxyType
from typing import overload

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..core.trial import FloatArray, ModeArray, Trial
from ..core.trialio import MIN_SAMPLES, MODE_COLUMNS, TrialFormatError

# The CSV reader's own checks, so both formats accept and refuse the same values alike.
from ..core.trialio.samples import (
    build_trial,
    check_metadata_item,
    check_tolerance_argument,
    float_columns,
    mode_code_columns,
    samples_problem,
)
from ..core.trialio.schema import _KEY_RE, _MODE_NAMES
from ..core.trialio.validate import (
    _check_declared_rate,
    _convert_columns,
    _Problem,
    column_names_problem,
    metadata_value_problem,
)
from ..core.types import UNLABELLED

FORMAT = "exotune-trial"
FORMAT_VERSION = 1
#: Key-value metadata under this prefix describes the file (format, export), not the trial.
RESERVED_PREFIX = "exotune."
FORMAT_KEY = RESERVED_PREFIX + "format"
VERSION_KEY = RESERVED_PREFIX + "format_version"
#: Keys other tools write for themselves; the reader skips them.
FOREIGN_KEYS = frozenset({"pandas"})
FOREIGN_PREFIX = "ARROW:"
UNITS: dict[str, str] = {
    "time_s": "s",
    "thigh_angle_deg": "deg",
    "grf": "any",
    "thigh_velocity_deg_s": "deg/s",
}
#: The most samples one trial file may have: 2 h at 250 Hz, 33 min at 1 kHz.
MAX_ROWS = 2_000_000
_NO_EXTRA: Mapping[str, str] = MappingProxyType({})


def trial_to_parquet(trial: Trial, extra: Mapping[str, str] = _NO_EXTRA) -> bytes:
    """Return the Parquet file of ``trial``.

    Parameters
    ----------
    trial
        The trial; its metadata becomes key-value metadata under the same keys.
    extra
        More key-value metadata about the file rather than the trial (session, trial
        number, status, exported_at, …), stored as ``exotune.<key>``; the reader skips it.

    Returns
    -------
    bytes
        A Parquet file: ``time_s``, ``thigh_angle_deg``, ``grf`` and whichever of
        ``thigh_velocity_deg_s`` (float64), ``mode``, ``fsm_mode`` (text, null where
        unlabelled) the trial has, plus ``exotune.format`` and ``exotune.format_version``.

    Raises
    ------
    ValueError
        What the reader would refuse: a metadata key that is not a word or starts with
        ``exotune.``, a value with a line break, a non-finite number, an unknown mode code.
    """
    metadata = {FORMAT_KEY: FORMAT, VERSION_KEY: str(FORMAT_VERSION)}
    for key, value in trial.metadata.items():
        check_metadata_item(key, value)
        if key.startswith(RESERVED_PREFIX):
            raise ValueError(
                f"metadata key {key!r}: keys starting with {RESERVED_PREFIX!r} are reserved"
            )
        metadata[key] = value
    for key, value in extra.items():
        check_metadata_item(key, value)
        if RESERVED_PREFIX + key in metadata:
            raise ValueError(f"extra key {key!r} names the file format; choose another key")
        metadata[RESERVED_PREFIX + key] = value

    fields: list[pa.Field] = []
    arrays: list[pa.Array] = []
    for column, floats in float_columns(trial):
        fields.append(
            pa.field(column, pa.float64(), nullable=False, metadata={"unit": UNITS[column]})
        )
        arrays.append(pa.array(floats, type=pa.float64()))
    names = np.array([*_MODE_NAMES, None], dtype=object)  # code -1 indexes the null
    for column, ints in mode_code_columns(trial):
        fields.append(pa.field(column, pa.string()))
        arrays.append(pa.array(names[ints], type=pa.string()))
    table = pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata=metadata))
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    data: bytes = sink.getvalue().to_pybytes()
    return data


def parquet_rows(data: bytes) -> int | None:
    """The row count a Parquet file's footer declares (nothing decoded); None if unreadable."""
    try:
        return int(pq.ParquetFile(pa.BufferReader(data)).metadata.num_rows)
    except (pa.ArrowException, OSError):
        return None


def read_parquet_trial(data: bytes, name: str, *, sample_rate_tolerance: float = 0.05) -> Trial:
    """Read and validate a trial Parquet file.

    Parameters
    ----------
    data
        The whole file.
    name
        Used as ``Trial.name`` and in error messages (usually the file name).
    sample_rate_tolerance
        As for :func:`exotune.core.trialio.read_trial`.

    Returns
    -------
    Trial
        The trial; its metadata holds the file's key-value metadata except the keys
        under ``exotune.`` and those pandas and Arrow write for themselves.

    Raises
    ------
    TrialFormatError
        For every problem with the file, first of: not a Parquet file, metadata,
        columns, row count, values (the earliest row over all columns), time, the
        declared sample rate. Row numbers count samples from 1.
    """
    check_tolerance_argument(sample_rate_tolerance)
    try:
        # ParquetFile, not read_table: read_table refuses a column name that appears twice.
        # The footer first: metadata, columns and row count are checked before any data is read.
        file = pq.ParquetFile(pa.BufferReader(data))
        schema, n = file.schema_arrow, file.metadata.num_rows
    except (pa.ArrowException, OSError) as exc:
        raise _unreadable(exc, name) from None
    metadata = _metadata(schema.metadata or {}, name)
    _check_columns(schema, name)
    _check_row_count(n, name)
    try:
        table = file.read()
    except (pa.ArrowException, OSError) as exc:
        raise _unreadable(exc, name) from None
    floats, modes, problem = _convert(table)
    if problem is None:
        texts = {c: _Shown(v) for c, v in floats.items()}
        rows = list(range(1, n + 1))
        problem = samples_problem(floats, texts, rows, metadata, sample_rate_tolerance)
    if problem is not None:
        message = problem.message.replace("(line ", "(row ")  # the core speaks of CSV lines
        raise TrialFormatError(
            f"row {problem.row + 1}: {message}", path=name, column=problem.column
        )
    if "sample_rate_hz" in metadata:
        try:
            _check_declared_rate(metadata["sample_rate_hz"], floats["time_s"], name, 0)
        except TrialFormatError as exc:
            raise TrialFormatError(f"metadata: {exc.message}", path=name) from None
    return build_trial(floats, modes, metadata, name)


def _check_row_count(n: int, name: str) -> None:
    """Refuse fewer samples than a trial needs, and more than one trial may have."""
    if n < MIN_SAMPLES:
        raise TrialFormatError(
            f"only {n} sample{'' if n == 1 else 's'}; a trial needs at least {MIN_SAMPLES}",
            path=name,
        )
    if n > MAX_ROWS:  # a few kB of run-length encoded Parquet can hold billions of rows
        raise TrialFormatError(
            f"the file has {n} samples; at most {MAX_ROWS} can be read as one trial",
            path=name,
        )


def _convert(
    table: pa.Table,
) -> tuple[dict[str, FloatArray], dict[str, ModeArray], _Problem | None]:
    """Every column as floats or mode codes, and the earliest problem over all columns."""
    floats: dict[str, FloatArray] = {}
    modes: dict[str, ModeArray] = {}
    problems: list[_Problem] = []
    for column in table.column_names:
        values = table.column(column)
        if column in MODE_COLUMNS:
            codes, problem = _mode_codes(column, values)
            if codes is not None:
                modes[column] = codes
        else:
            problem = _first_null(column, values)
            if problem is None:
                floats[column] = values.to_numpy().astype(np.float64)
        if problem is not None:
            problems.append(problem)
    return floats, modes, min(problems, key=lambda p: p.row, default=None)


def _unreadable(exc: BaseException, name: str) -> TrialFormatError:
    first_line = (str(exc).splitlines() or [type(exc).__name__])[0]
    return TrialFormatError(
        f"not a readable Parquet file ({first_line}); export it again as Parquet "
        "or use the trial CSV format",
        path=name,
    )


def _metadata(raw: Mapping[bytes, bytes], name: str) -> dict[str, str]:
    """The trial metadata of the file's key-value metadata; check format, version and values."""
    pairs: dict[str, str] = {}
    for raw_key, raw_value in raw.items():
        try:
            key, value = raw_key.decode("utf-8"), raw_value.decode("utf-8").strip()
        except UnicodeDecodeError:
            raise TrialFormatError(
                f"metadata key {raw_key!r} or its value is not UTF-8 text", path=name
            ) from None
        if key in FOREIGN_KEYS or key.startswith(FOREIGN_PREFIX):
            continue
        pairs[key] = value
    if FORMAT_KEY in pairs and pairs[FORMAT_KEY] != FORMAT:
        raise TrialFormatError(
            f"metadata {FORMAT_KEY} is {pairs[FORMAT_KEY]!r}: not an exotune trial "
            f"(expected {FORMAT!r})",
            path=name,
        )
    if VERSION_KEY in pairs and pairs[VERSION_KEY] != str(FORMAT_VERSION):
        raise TrialFormatError(
            f"metadata {VERSION_KEY} is {pairs[VERSION_KEY]!r}; this exotune reads version "
            f"{FORMAT_VERSION} (a newer exotune wrote the file?)",
            path=name,
        )
    metadata: dict[str, str] = {}
    for key, value in pairs.items():
        if key.startswith(RESERVED_PREFIX):
            continue
        if not _KEY_RE.fullmatch(key):
            raise TrialFormatError(
                f"metadata key {key!r} is not one word (letters, digits, _ . -, starting with "
                "a letter or _)",
                path=name,
            )
        if any(c in value for c in "\r\n\x00"):
            raise TrialFormatError(
                f"metadata value of {key!r} must be one line of text, got {value!r}", path=name
            )
        problem = metadata_value_problem(key, value)
        if problem is not None:
            raise TrialFormatError(f"metadata {problem}", path=name)
        metadata[key] = value
    return metadata


def _pandas_index_hint(column: str) -> str:
    if column.startswith("__index_level_"):
        return " (a pandas index: write the DataFrame with index=False)"
    return ""


def _check_columns(schema: pa.Schema, name: str) -> None:
    """Every column known, none twice, the required ones present, each of the right type."""
    columns: list[str] = schema.names
    problem = column_names_problem(columns, container="the file", hint=_pandas_index_hint)
    if problem is not None:
        message, column = problem
        raise TrialFormatError(message, path=name, column=column or None)
    for field in schema:
        kind = field.type
        if field.name in MODE_COLUMNS:
            text = (
                pa.types.is_string(kind)
                or pa.types.is_large_string(kind)
                or pa.types.is_string_view(kind)
                or pa.types.is_null(kind)
                or (pa.types.is_dictionary(kind) and pa.types.is_string(kind.value_type))
            )
            if not text:
                raise TrialFormatError(
                    f"the column holds {kind} values; {field.name} holds mode names as text "
                    f"({', '.join(_MODE_NAMES)}), null for unlabelled",
                    path=name,
                    column=field.name,
                )
        elif not (pa.types.is_floating(kind) or pa.types.is_integer(kind)):
            unit = UNITS[field.name]
            raise TrialFormatError(
                f"the column holds {kind} values; {field.name} must hold numbers "
                f"(float64{'' if unit == 'any' else ', in ' + unit})",
                path=name,
                column=field.name,
            )


def _mode_codes(column: str, values: pa.ChunkedArray) -> tuple[ModeArray | None, _Problem | None]:
    """Mode codes of a text column (null and blank: unlabelled), or its first unknown name.

    The names are checked once per distinct value, by the CSV reader's conversion;
    dictionary encoding keeps them in order of first appearance, so the first unknown
    name is also the earliest row with one.
    """
    encoded = values.cast(pa.string()).combine_chunks().dictionary_encode()
    distinct = [v or "" for v in encoded.dictionary.to_pylist()]
    _, converted, problem = _convert_columns({column: distinct})
    index = pc.fill_null(encoded.indices, -1).to_numpy()
    if problem is not None:
        row = int(np.flatnonzero(index == problem.row)[0])
        return None, _Problem(row, column, problem.message)
    codes = np.append(converted[column], np.int8(UNLABELLED))  # index -1: null, unlabelled
    return codes[index], None


def _first_null(column: str, values: pa.ChunkedArray) -> _Problem | None:
    if not values.null_count:
        return None
    row = int(np.flatnonzero(values.is_null().to_numpy(zero_copy_only=False))[0])
    return _Problem(row, column, f"empty value (null); {column} must be a number")


class _Shown(Sequence[str]):
    """The values of a typed column as the core's checks quote them (only on failure)."""

    __slots__ = ("_values",)

    def __init__(self, values: FloatArray) -> None:
        self._values = values

    def __len__(self) -> int:
        return len(self._values)

    @overload
    def __getitem__(self, index: int) -> str: ...

    @overload
    def __getitem__(self, index: slice) -> Sequence[str]: ...

    def __getitem__(self, index: int | slice) -> str | list[str]:
        if isinstance(index, slice):
            return [repr(x) for x in self._values[index].tolist()]
        return repr(float(self._values[index]))
