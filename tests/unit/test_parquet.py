"""Trials as Parquet (exotune.interchange.parquet, docs/export.md): round trips and every error."""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import LEGS, TrialFormatError, format_trial, parse_trial
from exotune.core.types import UNLABELLED
from exotune.interchange.parquet import MAX_ROWS, read_parquet_trial, trial_to_parquet

N = 12
RATE_HZ = 100.0


def parquet_of(columns: dict[str, Any], metadata: dict[str, str] | None = None) -> bytes:
    """A Parquet file of arbitrary columns (pyarrow arrays or lists) and key-value metadata."""
    names = list(columns)
    table = pa.Table.from_arrays(
        [pa.array(v) if isinstance(v, list) else v for v in columns.values()], names=names
    )
    if metadata is not None:
        table = table.replace_schema_metadata(metadata)
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    return bytes(sink.getvalue().to_pybytes())


def good(n: int = N, **changes: Any) -> dict[str, Any]:
    """The columns of a valid trial at 100 Hz, with some replaced (None removes one)."""
    columns: dict[str, Any] = {
        "time_s": [k / RATE_HZ for k in range(n)],
        "thigh_angle_deg": [10.0 + k for k in range(n)],
        "grf": [700.0 - k for k in range(n)],
        "mode": (["walk"] * (n // 2) + [None] + ["sit"] * n)[:n],
    }
    for name, values in changes.items():
        if values is None:
            del columns[name]
        else:
            columns[name] = values
    return columns


def with_value(column: str, row: int, value: Any) -> dict[str, Any]:
    """Good columns with the value at ``row`` (0-based) of ``column`` replaced."""
    columns = good()
    values = list(columns[column])
    values[row] = value
    columns[column] = values
    return columns


def error_of(data: bytes, name: str = "t.parquet") -> TrialFormatError:
    with pytest.raises(TrialFormatError) as info:
        read_parquet_trial(data, name)
    return info.value


# --- round trip --------------------------------------------------------------------------

_words = st.from_regex(r"[A-Za-z_][A-Za-z0-9_.-]{0,12}", fullmatch=True).filter(
    lambda k: not k.startswith("exotune.") and k != "pandas"
)
_values = st.text(alphabet=st.characters(blacklist_categories=("Cc", "Cs")), max_size=30).filter(
    lambda v: v == v.strip()
)


@st.composite
def trials(draw: st.DrawFn) -> Trial:
    n = draw(st.integers(2, 60))
    rate_hz = draw(st.sampled_from([50.0, 60.0, 100.0, 148.0, 500.0, 1000.0]))
    t0 = draw(st.floats(-1e3, 1e4, allow_nan=False))
    finite = st.floats(allow_nan=False, allow_infinity=False)
    modes = arrays(np.int8, n, elements=st.integers(UNLABELLED, 3))
    metadata = draw(st.dictionaries(_words, _values, max_size=4))
    if draw(st.booleans()):
        metadata["sample_rate_hz"] = repr(rate_hz)
    if draw(st.booleans()):
        metadata["leg"] = draw(st.sampled_from(LEGS))
    return Trial(
        time_s=t0 + np.arange(n) / rate_hz,
        thigh_angle_deg=draw(arrays(np.float64, n, elements=st.floats(-90, 180))),
        grf=draw(arrays(np.float64, n, elements=finite)),
        mode=draw(st.none() | modes),
        thigh_velocity_deg_s=draw(st.none() | arrays(np.float64, n, elements=finite)),
        fsm_mode=draw(st.none() | modes),
        metadata=metadata,
    )


def assert_same(read: Trial, written: Trial) -> None:
    for column in ("time_s", "thigh_angle_deg", "grf", "thigh_velocity_deg_s", "mode", "fsm_mode"):
        a, b = getattr(read, column), getattr(written, column)
        if b is None:
            assert a is None, column
        else:
            assert a.dtype == b.dtype, column
            np.testing.assert_array_equal(a, b, err_msg=column)
    assert list(read.metadata.items()) == list(written.metadata.items())


@settings(max_examples=150, deadline=None)
@given(
    trial=trials(),
    extra=st.dictionaries(_words.filter(lambda k: "format" not in k), _values, max_size=3),
)
def test_round_trip(trial: Trial, extra: dict[str, str]) -> None:
    read = read_parquet_trial(trial_to_parquet(trial, extra), "t.parquet")
    assert_same(read, trial)
    assert read.name == "t.parquet"


@settings(max_examples=40, deadline=None)
@given(trial=trials())
def test_parquet_and_csv_read_the_same_trial(trial: Trial) -> None:
    from_csv = parse_trial(format_trial(trial), name="t.csv")
    assert_same(read_parquet_trial(trial_to_parquet(trial), "t.parquet"), from_csv)


def test_simulated_trial_round_trips_and_the_layout_is_documented_types() -> None:
    trial = simulate_cohort(1, seed=2, exo_model="autonomyo", profile="typical", n_trials=1)[0][1][
        0
    ].trial
    data = trial_to_parquet(trial, {"session": "3", "exported_at": "2026-01-01T00:00:00+00:00"})
    assert_same(read_parquet_trial(data, "sim.parquet"), trial)
    table = pq.read_table(pa.BufferReader(data))
    schema = table.schema
    assert schema.names == ["time_s", "thigh_angle_deg", "grf", "mode"]
    assert [str(schema.field(c).type) for c in schema.names] == ["double"] * 3 + ["string"]
    assert schema.field("time_s").metadata == {b"unit": b"s"}
    meta = {k.decode(): v.decode() for k, v in schema.metadata.items()}
    assert meta["exotune.format"] == "exotune-trial"
    assert meta["exotune.format_version"] == "1"
    assert meta["exotune.session"] == "3"
    assert meta["subject"] == "SIM-001"
    assert table.column("mode").null_count == int(np.sum(trial.mode == UNLABELLED))


# --- what the reader accepts -------------------------------------------------------------


def test_integer_float32_float16_dictionary_and_null_columns_are_accepted() -> None:
    columns = good(
        time_s=pa.array(list(range(N)), type=pa.int32()),
        grf=pa.array([1.5] * N, type=pa.float32()),
        mode=pa.array(["walk", "sit"] * (N // 2)).dictionary_encode(),
        fsm_mode=pa.array([None] * N, type=pa.null()),
        thigh_velocity_deg_s=pa.array(np.full(N, 0.25, dtype=np.float16)),
    )
    trial = read_parquet_trial(parquet_of(columns, {"sample_rate_hz": "1"}), "t.parquet")
    assert trial.time_s.dtype == np.float64
    np.testing.assert_array_equal(trial.time_s, np.arange(N))
    assert trial.mode is not None
    assert trial.mode.tolist() == [0, 1] * (N // 2)
    assert trial.fsm_mode is not None
    assert set(trial.fsm_mode.tolist()) == {UNLABELLED}
    assert trial.thigh_velocity_deg_s is not None
    assert trial.thigh_velocity_deg_s.tolist() == [0.25] * N


def test_blank_and_null_modes_are_unlabelled_and_large_strings_work() -> None:
    modes = pa.array(["walk", "", None] + ["stair_ascent"] * (N - 3), type=pa.large_string())
    trial = read_parquet_trial(parquet_of(good(mode=modes)), "t.parquet")
    assert trial.mode is not None
    assert trial.mode[:4].tolist() == [0, UNLABELLED, UNLABELLED, 2]


def test_metadata_of_other_tools_and_of_the_export_is_not_trial_metadata() -> None:
    data = parquet_of(
        good(),
        {"pandas": '{"index_columns": []}', "exotune.session": "2", "subject": " S-1 "},
    )
    assert dict(read_parquet_trial(data, "t.parquet").metadata) == {"subject": "S-1"}


def test_a_file_without_exotune_format_keys_is_read() -> None:
    trial = read_parquet_trial(parquet_of(good()), "plain.parquet")
    assert len(trial) == N
    assert dict(trial.metadata) == {}


# --- every error, with its message ---------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "needle"),
    [
        (b"", "Parquet file size is 0 bytes"),
        (b"time_s,thigh_angle_deg,grf\n0,1,2\n", "magic bytes"),
        (b"PAR1" + b"\x00" * 20 + b"PAR1", "not a readable Parquet file"),
    ],
)
def test_not_a_parquet_file(data: bytes, needle: str) -> None:
    error = error_of(data)
    assert needle in str(error)
    assert str(error).startswith("t.parquet: not a readable Parquet file (")
    assert (error.path, error.line, error.column) == ("t.parquet", None, None)


def test_damaged_data_pages() -> None:
    data = bytearray(trial_to_parquet(_trial()))
    data[8:200] = b"\xff" * 192  # the magic and the footer intact, the pages not
    error = error_of(bytes(data))
    assert error.message.startswith("not a readable Parquet file (")


def test_more_rows_than_a_trial_may_have_are_refused_before_reading_them() -> None:
    zeros = pa.array(np.zeros(MAX_ROWS + 1))
    data = parquet_of({"time_s": zeros, "thigh_angle_deg": zeros, "grf": zeros})
    assert len(data) < 100_000  # run-length encoding: tiny files can hold many rows
    error = error_of(data)
    assert error.message == (
        f"the file has {MAX_ROWS + 1} samples; at most {MAX_ROWS} can be read as one trial"
    )


@pytest.mark.parametrize(
    ("columns", "column", "message"),
    [
        (good(grf=None), "grf", "missing required column(s) grf; the file must contain"),
        (
            good(time_s=None, grf=None),
            "time_s",
            "missing required column(s) time_s, grf;",
        ),
        (good(Mode=["walk"] * N), "Mode", "unknown column 'Mode'; did you mean 'mode'?"),
        (good(time=[0.0] * N), "time", "unknown column 'time'; did you mean 'time_s'?"),
        (
            good(__index_level_0__=list(range(N))),
            "__index_level_0__",
            "(a pandas index: write the DataFrame with index=False)",
        ),
        (good(angle=[0.0] * N), "angle", "allowed columns: time_s, thigh_angle_deg, grf, mode"),
    ],
)
def test_column_names(columns: dict[str, Any], column: str, message: str) -> None:
    error = error_of(parquet_of(columns))
    assert error.column == column
    assert message in error.message


def test_a_column_twice() -> None:
    columns = good()
    table = pa.Table.from_arrays(
        [pa.array(v) for v in columns.values()] + [pa.array(columns["grf"])],
        names=[*columns, "grf"],
    )
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    error = error_of(bytes(sink.getvalue().to_pybytes()))
    assert error.message == "column 'grf' appears twice in the file (columns 3 and 5)"


@pytest.mark.parametrize(
    ("column", "values", "message"),
    [
        (
            "time_s",
            [str(k) for k in range(N)],
            "the column holds string values; time_s must hold numbers (float64, in s)",
        ),
        (
            "time_s",
            pa.array(np.arange(N).astype("datetime64[ms]")),
            "the column holds timestamp[ms] values; time_s must hold numbers",
        ),
        ("grf", [True] * N, "the column holds bool values; grf must hold numbers (float64)"),
        (
            "mode",
            pa.array([0] * N, type=pa.int8()),
            "the column holds int8 values; mode holds mode names as text (walk, sit, "
            "stair_ascent, stair_descent), null for unlabelled",
        ),
    ],
)
def test_wrong_column_types(column: str, values: Any, message: str) -> None:
    error = error_of(parquet_of(good(**{column: values})))
    assert error.column == column
    assert error.message.startswith(message), error.message


@pytest.mark.parametrize(
    ("columns", "column", "message"),
    [
        (with_value("grf", 3, None), "grf", "row 4: empty value (null); grf must be a number"),
        (with_value("grf", 2, float("nan")), "grf", "row 3: value 'nan' is not a finite number"),
        (
            good(thigh_velocity_deg_s=[0.0] * 5 + [float("-inf")] + [0.0] * (N - 6)),
            "thigh_velocity_deg_s",
            "row 6: value '-inf' is not a finite number",
        ),
        (
            with_value("thigh_angle_deg", 1, 200.0),
            "thigh_angle_deg",
            "row 2: thigh angle 200.0 deg is outside the plausible range [-90, 180] deg "
            "(is it in radians?)",
        ),
        (
            with_value("mode", 4, "Walk"),
            "mode",
            "row 5: unknown mode 'Walk'; allowed: walk, sit, stair_ascent, stair_descent "
            "(or blank for unlabelled)",
        ),
        (
            with_value("time_s", 2, 0.01),
            "time_s",
            "row 3: time 0.01 s repeats the time of the previous sample (row 2); "
            "times must be strictly increasing",
        ),
        (
            with_value("time_s", 3, 0.0),
            "time_s",
            "row 4: time goes backwards: 0.0 s after 0.02 s (row 3); times must be strictly "
            "increasing",
        ),
        (
            good(time_s=[k / RATE_HZ for k in range(N - 1)] + [0.2]),
            "time_s",
            f"row {N}: irregular sampling: the interval from the previous sample (row {N - 1})",
        ),
    ],
)
def test_bad_values_name_row_and_column(columns: dict[str, Any], column: str, message: str) -> None:
    error = error_of(parquet_of(columns))
    assert error.message.startswith(message), error.message
    assert (error.line, error.column) == (None, column)
    assert str(error).startswith(f"t.parquet, column {column}: row ")


def test_the_earliest_row_over_all_columns_is_reported() -> None:
    columns = with_value("grf", 6, float("nan"))
    modes = list(columns["mode"])
    modes[2] = "stairs"
    columns["mode"] = modes
    assert error_of(parquet_of(columns)).message.startswith("row 3: unknown mode 'stairs'")


@pytest.mark.parametrize(
    ("n", "message"),
    [
        (1, "only 1 sample; a trial needs at least 2"),
        (0, "only 0 samples; a trial needs at least 2"),
    ],
)
def test_too_few_samples(n: int, message: str) -> None:
    types = {"time_s": pa.float64(), "thigh_angle_deg": pa.float64(), "grf": pa.float64()}
    columns = {k: pa.array(v, type=types.get(k, pa.string())) for k, v in good(n).items()}
    assert error_of(parquet_of(columns)).message == message


@pytest.mark.parametrize(
    ("metadata", "message"),
    [
        (
            {"sample_rate_hz": "fast"},
            "metadata sample_rate_hz must be a positive number of Hz, got 'fast'",
        ),
        ({"sample_rate_hz": "-100"}, "metadata sample_rate_hz must be a positive number"),
        ({"leg": "both"}, "metadata leg must be 'left' or 'right', got 'both'"),
        (
            {"exotune.format": "something-else"},
            "metadata exotune.format is 'something-else': not an exotune trial "
            "(expected 'exotune-trial')",
        ),
        (
            {"exotune.format": "exotune-trial", "exotune.format_version": "2"},
            "metadata exotune.format_version is '2'; this exotune reads version 1",
        ),
        ({"my key": "x"}, "metadata key 'my key' is not one word"),
        ({"note": "two\nlines"}, "metadata value of 'note' must be one line of text"),
        (
            {"sample_rate_hz": "50"},
            "metadata: sample_rate_hz is 50 but the samples are 100 Hz (12 samples over 0.11 s), "
            "more than 1% apart",
        ),
    ],
)
def test_bad_metadata(metadata: dict[str, str], message: str) -> None:
    error = error_of(parquet_of(good(), metadata))
    assert error.message.startswith(message), error.message
    assert (error.line, error.column) == (None, None)


def test_metadata_that_is_not_utf8() -> None:
    table = pa.Table.from_pydict(good()).replace_schema_metadata({b"source": b"caf\xe9"})
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    error = error_of(bytes(sink.getvalue().to_pybytes()))
    assert error.message == "metadata key b'source' or its value is not UTF-8 text"


def test_negative_tolerance_is_a_programming_error() -> None:
    with pytest.raises(ValueError, match="sample_rate_tolerance"):
        read_parquet_trial(parquet_of(good()), "t.parquet", sample_rate_tolerance=-1)


def test_sample_rate_tolerance_is_that_of_the_csv_reader() -> None:
    jitter = [k / RATE_HZ + (0.0008 if k % 2 else 0.0) for k in range(N)]
    with pytest.raises(TrialFormatError, match="irregular sampling"):
        read_parquet_trial(parquet_of(good(time_s=jitter)), "t.parquet")
    trial = read_parquet_trial(
        parquet_of(good(time_s=jitter)), "t.parquet", sample_rate_tolerance=0.2
    )
    assert len(trial) == N


# --- what the writer refuses ---------------------------------------------------------------


def _trial(**kwargs: Any) -> Trial:
    fields: dict[str, Any] = {
        "time_s": np.arange(4) / RATE_HZ,
        "thigh_angle_deg": np.ones(4),
        "grf": np.ones(4),
    }
    return Trial(**(fields | kwargs))


@pytest.mark.parametrize(
    ("kwargs", "extra", "match"),
    [
        ({"grf": np.array([1.0, np.nan, 1.0, 1.0])}, {}, r"grf\[1\] is nan"),
        ({"mode": np.array([0, 1, 7, 0], dtype=np.int8)}, {}, r"mode\[2\] = 7 is not a mode code"),
        ({"metadata": {"my key": "x"}}, {}, "must be a word"),
        ({"metadata": {"note": "a\nb"}}, {}, "must be one line"),
        ({"metadata": {"exotune.format": "x"}}, {}, "are reserved"),
        ({}, {"format": "x"}, "names the file format"),
        ({}, {"bad key": "x"}, "must be a word"),
    ],
)
def test_writer_refuses_what_cannot_be_read_back(
    kwargs: dict[str, Any], extra: dict[str, str], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        trial_to_parquet(_trial(**kwargs), extra)
