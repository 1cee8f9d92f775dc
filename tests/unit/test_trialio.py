"""Tests of the trial CSV reader/writer (docs/trial-format.md)."""

from __future__ import annotations

import pickle
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from exotune.core.trial import Trial
from exotune.core.trialio import (
    LEGS,
    TrialFormatError,
    format_trial,
    parse_trial,
    read_trial,
    write_trial,
)
from exotune.core.types import UNLABELLED, Mode

DOCS = Path(__file__).parents[2] / "docs" / "trial-format.md"
HEADER = "time_s,thigh_angle_deg,grf"


def good_rows(n: int = 12, rate_hz: float = 100.0) -> list[str]:
    """Rows of a valid trial at ``rate_hz`` with times rounded to 10 µs."""
    return [f"{k / rate_hz:.5f},{10.0 + k:.2f},{700.0 - k:.1f}" for k in range(n)]


def csv_text(
    *, meta: tuple[str, ...] = (), header: str = HEADER, rows: list[str] | None = None
) -> str:
    return "\n".join([*meta, header, *(good_rows() if rows is None else rows)]) + "\n"


def with_row(index: int, row: str, n: int = 12) -> list[str]:
    """Good rows with row ``index`` (0-based) replaced."""
    return with_rows({index: row}, good_rows(n))


def with_rows(changes: dict[int, str], rows: list[str] | None = None) -> list[str]:
    """``rows`` (default: good rows) with some rows (0-based) replaced."""
    out = list(good_rows() if rows is None else rows)
    for index, row in changes.items():
        out[index] = row
    return out


def make_trial(n: int = 50, rate_hz: float = 500.0, **kwargs: Any) -> Trial:
    rng = np.random.default_rng(7)
    fields: dict[str, Any] = {
        "time_s": np.arange(n) / rate_hz,
        "thigh_angle_deg": rng.uniform(-20, 60, n),
        "grf": rng.uniform(0, 800, n),
    }
    fields.update(kwargs)
    return Trial(**fields)


# --- the reference recording -------------------------------------------------------------


def test_reference_file_loads(data_dir: Path) -> None:
    path = data_dir / "opensim_subject01_walk1.csv"
    lines = path.read_text(encoding="utf-8").splitlines()
    n_samples = sum(1 for line in lines if line and not line.startswith("#")) - 1

    trial = read_trial(path)

    assert n_samples == 120
    assert len(trial) == n_samples
    assert trial.name == str(path)
    assert dict(trial.metadata) == {
        "subject": "opensim-subject01",
        "exo_model": "none",
        "sample_rate_hz": "60",
        "leg": "right",
        "source": (
            "recorded (OpenSim example data, gait2392 subject01 walk1; thigh = pelvis tilt"
            " + right hip flexion, grf = force plate 1 vertical)"
        ),
    }
    assert trial.sample_rate_hz == 60.0
    measured_hz = (len(trial) - 1) / trial.duration_s
    assert measured_hz == pytest.approx(60.0, rel=1e-3)
    assert trial.mode is not None
    assert np.all(trial.mode == Mode.WALK.code)
    assert trial.thigh_velocity_deg_s is None
    assert trial.fsm_mode is None
    assert trial.time_s[1] == 0.017
    assert trial.thigh_angle_deg[0] == 23.95


def test_reference_intervals_alternate_and_need_the_rounding_allowance(data_dir: Path) -> None:
    trial = read_trial(data_dir / "opensim_subject01_walk1.csv")
    intervals_ms = np.unique(np.round(np.diff(trial.time_s) * 1000, 6))
    assert intervals_ms.tolist() == [16.0, 17.0]
    # 0.016 deviates 5.9 % from the median 0.017: only the rounding allowance lets it pass.
    assert abs(0.016 - 0.017) > 0.05 * 0.017


def test_docs_example_parses() -> None:
    block = re.search(r"```text\n(.*?)```", DOCS.read_text(encoding="utf-8"), re.S)
    assert block is not None
    trial = parse_trial(block.group(1), name="example.csv")
    assert trial.mode is not None
    assert trial.mode.tolist() == [0, 0, 0, UNLABELLED, 1]
    assert trial.metadata["exo_model"] == "ewalk"


# --- round trip --------------------------------------------------------------------------

_words = st.from_regex(r"[A-Za-z_][A-Za-z0-9_.-]{0,12}", fullmatch=True)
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
    if draw(st.booleans()):
        metadata["source"] = "simulated"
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
    for column in ("time_s", "thigh_angle_deg", "grf", "thigh_velocity_deg_s"):
        a, b = getattr(read, column), getattr(written, column)
        if b is None:
            assert a is None, column
        else:
            assert a.dtype == np.float64
            np.testing.assert_array_equal(a, b, err_msg=column)
    for column in ("mode", "fsm_mode"):
        a, b = getattr(read, column), getattr(written, column)
        if b is None:
            assert a is None, column
        else:
            assert a.dtype == np.int8
            np.testing.assert_array_equal(a, b, err_msg=column)
    assert list(read.metadata.items()) == list(written.metadata.items())


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(trial=trials())
def test_write_read_round_trip(trial: Trial, tmp_path: Path) -> None:
    path = tmp_path / "trial.csv"
    write_trial(trial, path)
    read = read_trial(path)
    assert_same(read, trial)
    assert read.name == str(path)


def test_round_trip_500_hz_keeps_time_exactly() -> None:
    trial = make_trial(n=5000, rate_hz=500.0, time_s=1234.5678 + np.arange(5000) / 500.0)
    read = parse_trial(format_trial(trial))
    np.testing.assert_array_equal(read.time_s, trial.time_s)


def test_format_writes_metadata_header_and_blank_modes() -> None:
    trial = Trial(
        time_s=np.array([0.0, 0.01]),
        thigh_angle_deg=np.array([1.5, 2.0]),
        grf=np.array([0.0, 3.25]),
        mode=np.array([UNLABELLED, Mode.STAIR_DESCENT.code], dtype=np.int8),
        metadata={"source": "simulated", "subject": "S1", "note": ""},
    )
    assert format_trial(trial) == (
        "# source: simulated\n"
        "# subject: S1\n"
        "# note:\n"
        "time_s,thigh_angle_deg,grf,mode\n"
        "0.0,1.5,0.0,\n"
        "0.01,2.0,3.25,stair_descent\n"
    )


def test_write_replaces_atomically_and_leaves_no_temporary(tmp_path: Path) -> None:
    path = tmp_path / "trial.csv"
    path.write_text("old", encoding="utf-8")
    write_trial(make_trial(), path)
    assert [p.name for p in tmp_path.iterdir()] == ["trial.csv"]
    assert len(read_trial(path)) == 50


def test_failed_write_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "trial.csv"
    path.write_text("old", encoding="utf-8")
    bad = make_trial(n=3, grf=np.array([1.0, np.nan, 2.0]))
    with pytest.raises(ValueError, match=r"grf\[1\] is nan"):
        write_trial(bad, path)
    assert path.read_text(encoding="utf-8") == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["trial.csv"]


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"metadata": {"two words": "x"}}, "must be a word"),
        ({"metadata": {"subject": "a\nb"}}, "must be one line"),
        ({"mode": np.array([0, 4, 0], dtype=np.int8)}, r"mode\[1\] = 4"),
        ({"fsm_mode": np.array([0, -2, 0], dtype=np.int8)}, r"fsm_mode\[1\] = -2"),
        ({"thigh_velocity_deg_s": np.array([0.0, 1.0, np.inf])}, r"thigh_velocity_deg_s\[2\]"),
    ],
)
def test_format_refuses_what_cannot_be_read_back(kwargs: dict[str, Any], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        format_trial(make_trial(n=3, **kwargs))


# --- accepted variations -----------------------------------------------------------------


def test_column_order_is_free() -> None:
    text = "fsm_mode,grf,mode,time_s,thigh_velocity_deg_s,thigh_angle_deg\n" + "\n".join(
        f"sit,{700 - k},walk,{k / 100:.2f},{k * 2.5},{10 + k}" for k in range(5)
    )
    trial = parse_trial(text)
    np.testing.assert_array_equal(trial.time_s, [0.0, 0.01, 0.02, 0.03, 0.04])
    np.testing.assert_array_equal(trial.thigh_angle_deg, [10, 11, 12, 13, 14])
    np.testing.assert_array_equal(trial.grf, [700, 699, 698, 697, 696])
    assert trial.thigh_velocity_deg_s is not None
    np.testing.assert_array_equal(trial.thigh_velocity_deg_s, [0, 2.5, 5, 7.5, 10])
    assert trial.mode is not None
    assert trial.fsm_mode is not None
    assert set(trial.mode.tolist()) == {Mode.WALK.code}
    assert set(trial.fsm_mode.tolist()) == {Mode.SIT.code}


def test_absent_optional_columns_are_none_and_blank_modes_unlabelled() -> None:
    plain = parse_trial(csv_text())
    assert plain.mode is None
    assert plain.thigh_velocity_deg_s is None
    assert plain.fsm_mode is None
    rows = [f"{r},{m}" for r, m in zip(good_rows(4), ["walk", "", " sit ", ""], strict=True)]
    labelled = parse_trial(csv_text(header=HEADER + ",mode", rows=rows))
    assert labelled.mode is not None
    assert labelled.mode.dtype == np.int8
    assert labelled.mode.tolist() == [0, UNLABELLED, 1, UNLABELLED]


def test_crlf_line_endings(tmp_path: Path) -> None:
    path = tmp_path / "crlf.csv"
    path.write_bytes(csv_text(meta=("# subject: S2",)).replace("\n", "\r\n").encode())
    trial = read_trial(path)
    assert len(trial) == 12
    assert trial.metadata == {"subject": "S2"}


def test_cr_line_endings_count_lines() -> None:
    text = csv_text(rows=with_row(3, "0.03000,abc,1")).replace("\n", "\r")
    with pytest.raises(TrialFormatError) as info:
        parse_trial(text)
    assert info.value.line == 5


def test_byte_order_mark(tmp_path: Path) -> None:
    path = tmp_path / "bom.csv"
    path.write_bytes(b"\xef\xbb\xbf" + csv_text().encode())
    assert len(read_trial(path)) == 12
    assert len(parse_trial("\ufeff" + csv_text())) == 12


def test_comments_blank_lines_unknown_keys_and_whitespace() -> None:
    text = csv_text(
        meta=(
            "# Recorded by J. Doe",
            "#",
            "",
            "#subject:S3",
            "#   lab_room :  B 12 : north  ",
            "# see https://example.org/protocol",
            "# exo_model: some new prototype",
        ),
        header=" time_s , thigh_angle_deg ,grf ",
        rows=[*good_rows(6), "", "   ", *good_rows(12)[6:]],
    )
    trial = parse_trial(text)
    assert len(trial) == 12
    assert dict(trial.metadata) == {
        "subject": "S3",
        "lab_room": "B 12 : north",
        "exo_model": "some new prototype",
    }


def test_quoted_fields() -> None:
    rows = [f'"{k / 100:.2f}",{10 + k},"{700 - k}","walk"' for k in range(4)]
    trial = parse_trial(csv_text(header='"time_s",thigh_angle_deg,grf,"mode"', rows=rows))
    assert trial.mode is not None
    assert trial.mode.tolist() == [0, 0, 0, 0]


def test_ms_rounded_rates_load() -> None:
    for rate_hz in (60.0, 120.0, 240.0):
        rows = [f"{round(k / rate_hz, 3):.3f},10,0" for k in range(600)]
        trial = parse_trial(csv_text(meta=(f"# sample_rate_hz: {rate_hz:g}",), rows=rows))
        assert len(trial) == 600


def test_larger_tolerance_accepts_jitter() -> None:
    rows = with_row(5, "0.05700,15,695")  # 7 ms then 3 ms at 100 Hz
    with pytest.raises(TrialFormatError):
        parse_trial(csv_text(rows=rows))
    assert len(parse_trial(csv_text(rows=rows), sample_rate_tolerance=0.8)) == 12


def test_negative_tolerance_is_a_programming_error() -> None:
    with pytest.raises(ValueError, match="sample_rate_tolerance"):
        parse_trial(csv_text(), sample_rate_tolerance=-0.1)


def test_thirty_thousand_rows_round_trip() -> None:
    """A 1-minute 500 Hz trial with every column (its speed: benchmarks/bench_core.py)."""
    n = 30_000
    rng = np.random.default_rng(1)
    trial = make_trial(
        n=n,
        rate_hz=500.0,
        mode=rng.integers(-1, 4, n).astype(np.int8),
        thigh_velocity_deg_s=rng.normal(0, 100, n),
        fsm_mode=rng.integers(-1, 4, n).astype(np.int8),
        metadata={"sample_rate_hz": "500", "source": "simulated"},
    )
    read = parse_trial(format_trial(trial))
    assert len(read) == n
    np.testing.assert_array_equal(read.mode, trial.mode)
    np.testing.assert_array_equal(read.fsm_mode, trial.fsm_mode)
    np.testing.assert_allclose(read.thigh_velocity_deg_s, trial.thigh_velocity_deg_s, rtol=1e-6)


# --- the error ---------------------------------------------------------------------------


def test_error_message_format(tmp_path: Path) -> None:
    path = tmp_path / "trial-01.csv"
    rows = good_rows(60)
    rows[55] = "0.55000,abc,645.0"
    path.write_text(csv_text(rows=rows), encoding="utf-8")
    with pytest.raises(TrialFormatError) as info:
        read_trial(path)
    err = info.value
    assert isinstance(err, ValueError)
    assert (err.path, err.line, err.column) == (str(path), 57, "thigh_angle_deg")
    assert err.message == "value 'abc' is not a number"
    assert str(err) == f"{path}, line 57, column thigh_angle_deg: value 'abc' is not a number"


def test_error_without_line_or_column() -> None:
    err = TrialFormatError("the file is empty", path="t.csv")
    assert str(err) == "t.csv: the file is empty"
    assert str(TrialFormatError("x", path="t.csv", line=3)) == "t.csv, line 3: x"


def test_error_survives_pickling() -> None:
    err = TrialFormatError("bad", path="t.csv", line=4, column="grf")
    copy = pickle.loads(pickle.dumps(err))
    assert (copy.path, copy.line, copy.column, copy.message) == ("t.csv", 4, "grf", "bad")
    assert str(copy) == str(err)


# --- bad input: one case each, naming the line and column ----------------------------------

M = "# subject: S1"  # one metadata line, so data rows start at line 3
BAD_CASES = {
    "empty file": ("", None, None, "the file is empty"),
    "blank lines only": ("\n  \n\n", None, None, "the file is empty"),
    "metadata only": ("# subject: S1\n# a comment\n", None, None, "no header line"),
    "header only": (f"{M}\n{HEADER}\n", 2, None, "header but no samples"),
    "one sample": (csv_text(rows=good_rows(1)), 2, None, "only 1 sample"),
    "numbers instead of header": (
        csv_text(header="0.0,1.0,2.0"),
        1,
        None,
        "expected the header",
    ),
    "missing required column": (
        csv_text(header="time_s,grf", rows=["0,1", "0.01,2"]),
        1,
        "thigh_angle_deg",
        "missing required column(s) thigh_angle_deg",
    ),
    "misspelt column": (
        csv_text(header=HEADER + ",Mode"),
        1,
        "Mode",
        "unknown column 'Mode'; did you mean 'mode'",
    ),
    "unknown column lists allowed": (
        csv_text(header=HEADER + ",knee_angle_deg"),
        1,
        "knee_angle_deg",
        "allowed columns: time_s, thigh_angle_deg, grf, mode, thigh_velocity_deg_s, fsm_mode",
    ),
    "semicolon separated": (
        "time_s;thigh_angle_deg;grf\n0;1;2\n0.01;1;2\n",
        1,
        "time_s;thigh_angle_deg;grf",
        "comma-separated",
    ),
    "duplicate column": (
        csv_text(header="time_s,grf,thigh_angle_deg,grf"),
        1,
        "grf",
        "column 'grf' appears twice in the header (columns 2 and 4)",
    ),
    "empty column name": (
        csv_text(header=HEADER + ","),
        1,
        None,
        "column 4 of the header has no name",
    ),
    "the first wrong name in header order": (
        "time_s,Grf,,thigh_angle_deg\n0,1,2,3\n0.01,1,2,3\n",
        1,
        "Grf",
        "unknown column 'Grf'; did you mean 'grf'?",
    ),
    "too many fields": (csv_text(rows=with_row(4, "0.04,1,2,3")), 6, None, "4 fields but"),
    "too few fields": (
        csv_text(rows=with_row(4, "0.04,1")),
        6,
        None,
        "2 fields but the header has 3",
    ),
    "comment after header": (csv_text(rows=with_row(2, "# pause")), 4, None, "only allowed before"),
    "unclosed quote": (csv_text(rows=with_row(2, '"0.02,1,2')), 4, None, "badly quoted"),
    "text in angle": (
        csv_text(rows=with_row(6, "0.06000,abc,1")),
        8,
        "thigh_angle_deg",
        "value 'abc' is not a number",
    ),
    "text in time": (csv_text(rows=with_row(3, "t3,1,1")), 5, "time_s", "value 't3'"),
    "empty grf": (csv_text(rows=with_row(3, "0.03000,1,")), 5, "grf", "empty value"),
    "underscore number": (csv_text(rows=with_row(3, "0.03000,1,1_000")), 5, "grf", "'1_000'"),
    "earliest column problem wins": (
        csv_text(rows=with_rows({9: "x,1,1", 5: "0.05000,1,y"})),
        7,
        "grf",
        "value 'y' is not a number",
    ),
    "nan string": (csv_text(rows=with_row(5, "0.05000,nan,1")), 7, "thigh_angle_deg", "'nan'"),
    "inf string": (
        csv_text(rows=with_row(5, "0.05000,1,inf")),
        7,
        "grf",
        "value 'inf' is not a finite number",
    ),
    "overflow": (
        csv_text(rows=with_row(5, "0.05000,1,1e400")),
        7,
        "grf",
        "'1e400' is not a finite",
    ),
    "nan velocity": (
        csv_text(
            header=HEADER + ",thigh_velocity_deg_s",
            rows=with_rows({5: "0.05000,1,1,NaN"}, [f"{r},0" for r in good_rows()]),
        ),
        7,
        "thigh_velocity_deg_s",
        "'NaN' is not a finite number",
    ),
    "angle above range": (
        csv_text(rows=with_row(7, "0.07000,180.5,1")),
        9,
        "thigh_angle_deg",
        "outside the plausible range [-90, 180] deg",
    ),
    "angle below range (radians?)": (
        csv_text(rows=with_row(7, "0.07000,-91,1")),
        9,
        "thigh_angle_deg",
        "thigh angle -91 deg is outside",
    ),
    "duplicated time": (
        csv_text(rows=with_row(4, "0.03000,1,1")),
        6,
        "time_s",
        "time 0.03000 s repeats the time of the previous sample (line 5)",
    ),
    "time backwards": (
        csv_text(rows=with_row(4, "0.02500,1,1")),
        6,
        "time_s",
        "time goes backwards: 0.02500 s after 0.03000 s (line 5)",
    ),
    "dropped sample": (
        csv_text(rows=[*good_rows(12)[:6], *good_rows(13)[7:]]),
        8,
        "time_s",
        "irregular sampling: the interval from the previous sample (line 7) is 0.02 s but the"
        " median interval is 0.01 s, more than 0.0005 s apart (sample_rate_tolerance=0.05);"
        " are samples missing?",
    ),
    "jitter beyond tolerance and rounding": (
        csv_text(rows=with_row(5, "0.05600,1,1")),
        7,
        "time_s",
        "is 0.016 s but the median interval is 0.01 s, more than 0.0015 s apart"
        " (sample_rate_tolerance=0.05)",
    ),
    "jitter on a grid as coarse as the sampling": (
        csv_text(rows=with_rows({5: "0.011,1,1"}, [f"{k * 0.002:.3f},1,1" for k in range(12)])),
        7,
        "time_s",
        "is 0.003 s but the median interval is 0.002 s, more than 0.0001 s apart",
    ),
    "unknown mode": (
        csv_text(
            header=HEADER + ",mode",
            rows=with_rows({3: "0.03000,1,1,stairs"}, [f"{r},walk" for r in good_rows()]),
        ),
        5,
        "mode",
        "unknown mode 'stairs'; allowed: walk, sit, stair_ascent, stair_descent",
    ),
    "unknown fsm_mode (case)": (
        csv_text(header="fsm_mode," + HEADER, rows=[f"Walk,{r}" for r in good_rows(3)]),
        2,
        "fsm_mode",
        "unknown mode 'Walk'",
    ),
    "sample rate not a number": (
        csv_text(meta=(M, "# sample_rate_hz: fast")),
        2,
        None,
        "sample_rate_hz must be a positive number of Hz, got 'fast'",
    ),
    "sample rate zero": (csv_text(meta=("# sample_rate_hz: 0",)), 1, None, "got '0'"),
    "sample rate negative": (csv_text(meta=("# sample_rate_hz: -100",)), 1, None, "got '-100'"),
    "sample rate nan": (csv_text(meta=("# sample_rate_hz: nan",)), 1, None, "got 'nan'"),
    "sample rate inf": (csv_text(meta=("# sample_rate_hz: inf",)), 1, None, "got 'inf'"),
    "sample rate blank": (csv_text(meta=("# sample_rate_hz:",)), 1, None, "got ''"),
    "sample rate disagrees": (
        csv_text(meta=(M, "# sample_rate_hz: 102", "# leg: left")),
        2,
        None,
        "sample_rate_hz is 102 but the samples are 100 Hz (12 samples over 0.11 s)",
    ),
    "leg": (
        csv_text(meta=(M, "# leg: both")),
        2,
        None,
        "leg must be 'left' or 'right', got 'both'",
    ),
    "leg capitalised": (csv_text(meta=("# leg: Left",)), 1, None, "got 'Left'"),
    "declared tolerance beyond its bound": (
        csv_text(meta=(M, "# sample_rate_tolerance: 1.5")),
        2,
        None,
        "sample_rate_tolerance must be a number from 0 to 0.9 (a fraction of the sample "
        "interval), got '1.5'",
    ),
    "declared tolerance not a number": (
        csv_text(meta=("# sample_rate_tolerance: wide",)),
        1,
        None,
        "got 'wide'",
    ),
    "jitter beyond the declared tolerance": (
        csv_text(meta=("# sample_rate_tolerance: 0.2",), rows=with_row(5, "0.05600,1,1")),
        8,
        "time_s",
        "more than 0.003 s apart (sample_rate_tolerance=0.2)",
    ),
    "duplicate metadata key": (
        csv_text(meta=(M, "# leg: left", "# subject: S2")),
        3,
        None,
        "metadata key 'subject' appears twice (first on line 1)",
    ),
    "NUL character": (csv_text(rows=with_row(2, "0.02\x00,1,1")), 4, None, "NUL"),
}


@pytest.mark.parametrize(
    ("text", "line", "column", "fragment"), list(BAD_CASES.values()), ids=list(BAD_CASES)
)
def test_bad_input(text: str, line: int | None, column: str | None, fragment: str) -> None:
    with pytest.raises(TrialFormatError) as info:
        parse_trial(text, name="bad.csv")
    err = info.value
    assert fragment in err.message
    assert (err.line, err.column) == (line, column)
    where = (
        "bad.csv" + (f", line {line}" if line else "") + (f", column {column}" if column else "")
    )
    assert str(err) == f"{where}: {err.message}"


def test_sample_rate_within_one_percent_is_fine() -> None:
    assert len(parse_trial(csv_text(meta=("# sample_rate_hz: 100.9",)))) == 12


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.csv"
    with pytest.raises(TrialFormatError, match="cannot read the file") as info:
        read_trial(path)
    assert (info.value.path, info.value.line) == (str(path), None)


def test_directory_is_not_a_trial(tmp_path: Path) -> None:
    with pytest.raises(TrialFormatError, match="cannot read the file"):
        read_trial(tmp_path)


def test_latin1_file_names_the_line(tmp_path: Path) -> None:
    path = tmp_path / "latin1.csv"
    path.write_bytes(
        csv_text(meta=("# subject: S1", "# source: Lausanne, Gen\xe8ve")).encode("latin-1")
    )
    with pytest.raises(TrialFormatError, match=r"not UTF-8 text \(byte 0xe8\)") as info:
        read_trial(path)
    assert info.value.line == 2


def test_utf16_file(tmp_path: Path) -> None:
    path = tmp_path / "utf16.csv"
    path.write_bytes(csv_text().encode("utf-16"))
    with pytest.raises(TrialFormatError, match="UTF-16"):
        read_trial(path)


def test_binary_garbage_never_escapes_as_another_error(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    for k in range(50):
        path = tmp_path / f"garbage{k}.bin"
        path.write_bytes(rng.integers(0, 256, 200, dtype=np.uint8).tobytes())
        with pytest.raises(TrialFormatError):
            read_trial(path)


@settings(max_examples=300, deadline=None)
@given(text=st.text(alphabet=st.sampled_from(list('0123456789.,-e#:\n\r" abnitws_')), max_size=200))
def test_arbitrary_text_raises_only_trial_format_error(text: str) -> None:
    header = "time_s,thigh_angle_deg,grf,mode\n"
    for candidate in (text, header + text):
        try:
            parse_trial(candidate)
        except TrialFormatError:
            pass


def test_a_file_may_declare_a_wider_tolerance_for_its_own_time_stamps() -> None:
    """A live trial's export steps at its device chunks' boundaries and says so."""
    stepped = with_row(5, "0.05400,1,1")  # 40 % of an interval off
    with pytest.raises(TrialFormatError, match="irregular sampling"):
        parse_trial(csv_text(rows=stepped))
    trial = parse_trial(csv_text(meta=("# sample_rate_tolerance: 0.41",), rows=stepped))
    assert trial.time_s[5] == 0.054
    assert trial.metadata["sample_rate_tolerance"] == "0.41"
    # never narrower than the reader's own tolerance
    assert len(parse_trial(csv_text(meta=("# sample_rate_tolerance: 0",)))) == 12
