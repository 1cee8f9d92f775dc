"""Hostile inputs for test_hostile_inputs.py: mostly valid trial files and chunks, then corrupted.

Each strategy builds a valid input first (a regular trial CSV, an EXO1 body, a JSON chunk or
label), then applies a few corruptions drawn from the kinds a clinic's files and a broken or
hostile device produce: NaN/inf/huge/subnormal numbers, out-of-range angles, wrong field
counts and lengths, repeated or backwards times, BOMs, NUL bytes, unicode, truncation, huge
lines, wrong magic/version/sample counts. Some examples stay valid, so the properties also
see what is accepted.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import numpy as np
from hypothesis import strategies as st

from exotune.core.trial import Trial
from exotune.core.trialio import (
    COLUMNS,
    LEGS,
    MIN_SAMPLES,
    THIGH_ANGLE_RANGE_DEG,
    TrialFormatError,
    format_trial,
    parse_trial,
)
from exotune.core.types import MODES, UNLABELLED
from exotune.server.api.ingest import parse_chunk
from exotune.server.db.models import SampleChunkRow
from exotune.server.errors import InvalidInputError
from exotune.server.schemas.trials import MAX_CHUNK_SAMPLES
from exotune.server.services import chunks, ingest

MODE_NAMES = [m.value for m in MODES]
RATE_HZ = 100.0

# Field texts a number column must refuse or survive (never crash on).
HOSTILE_NUMBERS = [
    "nan", "NaN", "-nan", "inf", "-inf", "Infinity", "1e308", "-1e308", "1.7976931348623157e308",
    "1e309", "-1e400", "3.5e38", "1e-320", "5e-324", "-0", "0x10", "1_000", "", " ", "abc", "٣",
    "１", "1,5", "1.2.3", "+-1", "9" * 400, "\ufeff1", "\u00a01", "🦿", "1e", ".", "-91",
    "180.0000001", "-90", "180", '"1"', '"', "1\x00", "\u202e1",
]  # fmt: skip
HOSTILE_TEXT = ["", " ", "Walk", "stairs", "\x00", "\ufeff", "🦿", "ü" * 300, "\u202e", "a,b", '"']
HOSTILE_FLOATS = [
    math.nan, math.inf, -math.inf, 0.0, -0.0, -1.0, 5e-324, 1e-300, 1e-6, 1e308, -1e308, 1e6,
    100_000.0, 100_000.1, 3.5e38, 2.0**53,
]  # fmt: skip
F32_SPECIALS = [
    math.nan, math.inf, -math.inf, 3.4e38, -3.4e38, 1e-45, -90.0001, 180.0001, 1000.0, -1e30,
]  # fmt: skip
# JSON tokens, valid or not, a chunk or label field may be given.
HOSTILE_JSON = [
    "NaN", "Infinity", "-Infinity", "1e999", "-1e999", "1e308", "1e-400", "10" + "0" * 400, "-0",
    "null", "true", '"1"', '""', "[]", "{}", "[null]", '["walk"]', '"\\u0000"', '"\\ud800"',
    '"🦿"', "1.5", "-1", "0", "[1e308]", "[NaN]", "[" * 2000 + "]" * 2000, "[-91]", "[181]",
]  # fmt: skip


@st.composite
def valid_trial_lines(draw: st.DrawFn, *, subject: str | None = None) -> list[str]:
    """The lines of a valid trial file: metadata, a header in any order, regular samples."""
    n = draw(st.integers(MIN_SAMPLES, 30))
    rate_hz = draw(st.sampled_from([50.0, 60.0, RATE_HZ, 1000.0]))
    t0_s = draw(st.sampled_from([0.0, 12.5, 1.7e9]))
    optional = draw(st.lists(st.sampled_from(COLUMNS[3:]), unique=True))
    columns = draw(st.permutations(["time_s", "thigh_angle_deg", "grf", *optional]))
    low, high = THIGH_ANGLE_RANGE_DEG

    def numbers(low: float, high: float) -> list[str]:
        return [repr(x) for x in draw(st.lists(st.floats(low, high), min_size=n, max_size=n))]

    modes = st.lists(st.sampled_from([*MODE_NAMES, ""]), min_size=n, max_size=n)
    cells: dict[str, list[str]] = {
        "time_s": [repr(t0_s + i / rate_hz) for i in range(n)],
        "thigh_angle_deg": numbers(low, high),
        "grf": numbers(-1e4, 1e4),
        "thigh_velocity_deg_s": numbers(-1e3, 1e3),
        "mode": draw(modes),
        "fsm_mode": draw(modes),
    }
    metadata: list[str] = []
    if subject is not None and draw(st.booleans()):
        metadata.append(f"# subject: {subject}")
    if draw(st.booleans()):
        metadata.append(f"# sample_rate_hz: {rate_hz:g}")
    if draw(st.booleans()):
        metadata.append(f"# leg: {draw(st.sampled_from(LEGS))}")
    if draw(st.booleans()):
        source = draw(st.text(max_size=20)).replace("\r", " ").replace("\n", " ")
        metadata.append(f"# source: {source}")
    rows = [",".join(cells[c][i] for c in columns) for i in range(n)]
    return [*metadata, ",".join(columns), *rows]


def _cell(lines: list[str], draw: st.DrawFn, value: str) -> list[str]:
    data = [i for i, line in enumerate(lines) if line and not line.startswith("#")][1:]
    if not data:
        return lines
    index = draw(st.sampled_from(data))
    fields = lines[index].split(",")
    fields[draw(st.integers(0, len(fields) - 1))] = value
    return [*lines[:index], ",".join(fields), *lines[index + 1 :]]


@st.composite
def corrupt_lines(draw: st.DrawFn, lines: list[str]) -> list[str]:
    """Apply one corruption to the lines of a trial file."""
    kind = draw(
        st.sampled_from(
            [
                "number", "text", "drop_field", "add_field", "repeat_row", "swap_rows",
                "bom", "nul", "truncate", "huge_line", "header", "metadata", "comment",
                "unicode_line", "header_only", "quote", "blank_lines",
            ]
        )
    )  # fmt: skip
    header = next((i for i, line in enumerate(lines) if not line.startswith("#")), 0)
    if kind == "number":
        return _cell(lines, draw, draw(st.sampled_from(HOSTILE_NUMBERS)))
    if kind == "text":
        return _cell(lines, draw, draw(st.sampled_from(HOSTILE_TEXT) | st.text(max_size=8)))
    row = draw(st.integers(0, len(lines) - 1))
    if kind == "drop_field":
        return [*lines[:row], lines[row].rpartition(",")[0], *lines[row + 1 :]]
    if kind == "add_field":
        return [*lines[:row], lines[row] + ",1", *lines[row + 1 :]]
    if kind == "repeat_row":
        return [*lines[: row + 1], lines[row], *lines[row + 1 :]]
    if kind == "swap_rows":
        other = draw(st.integers(0, len(lines) - 1))
        swapped = list(lines)
        swapped[row], swapped[other] = lines[other], lines[row]
        return swapped
    if kind == "bom":
        return [*lines[:row], "\ufeff" + lines[row], *lines[row + 1 :]]
    if kind == "nul":
        at = draw(st.integers(0, len(lines[row])))
        return [*lines[:row], lines[row][:at] + "\x00" + lines[row][at:], *lines[row + 1 :]]
    if kind == "truncate":
        text = "\n".join(lines)
        return text[: draw(st.integers(0, len(text)))].split("\n")
    if kind == "huge_line":
        return [
            *lines[:row],
            ",".join(["1"] * draw(st.sampled_from([3, 10_000]))) * 10,
            *lines[row:],
        ]
    if kind == "header":
        names = lines[header].split(",")
        names[draw(st.integers(0, len(names) - 1))] = draw(
            st.sampled_from(["Mode", "time", "", "time_s", "grf ", "🦿", "thigh_angle_deg\x00"])
        )
        return [*lines[:header], ",".join(names), *lines[header + 1 :]]
    if kind == "metadata":
        key = draw(st.sampled_from(["sample_rate_hz", "leg", "subject", "ké", "a b", "_x"]))
        value = draw(st.sampled_from([*HOSTILE_NUMBERS, *HOSTILE_TEXT, "1e-320", "0", "-1"]))
        return [f"# {key}: {value}", *lines]
    if kind == "comment":
        return [*lines, "# a comment after the header"]
    if kind == "unicode_line":
        return [*lines[:row], draw(st.text(max_size=30)), *lines[row:]]
    if kind == "header_only":
        return lines[: header + 1]
    if kind == "quote":
        return [*lines[:row], '"' + lines[row], *lines[row + 1 :]]
    return [*lines[:row], "", "   ", *lines[row:]]


@st.composite
def hostile_trial_text(draw: st.DrawFn, *, subject: str | None = None) -> str:
    """A trial file's text: valid, then 0–3 corruptions, with some line ending."""
    lines = draw(valid_trial_lines(subject=subject))
    for _ in range(draw(st.integers(0, 3))):
        lines = draw(corrupt_lines(lines))
    ending = draw(st.sampled_from(["\n", "\r\n", "\r"]))
    text = ending.join(lines) + (ending if draw(st.booleans()) else "")
    return ("\ufeff" if draw(st.booleans()) else "") + text


@st.composite
def hostile_trial_bytes(draw: st.DrawFn, *, subject: str | None = None) -> bytes:
    """A trial file's bytes: UTF-8 mostly, or another encoding, invalid bytes, empty."""
    text = draw(hostile_trial_text(subject=subject))
    encoding = draw(st.sampled_from(["utf-8"] * 6 + ["utf-16", "latin-1", "cut", "bad", "empty"]))
    if encoding == "empty":
        return b""
    if encoding in ("utf-8", "cut", "bad"):
        data = text.encode("utf-8", "surrogatepass")
        if encoding == "cut":  # ends inside a multi-byte character, maybe
            return data + "ü".encode()[:1]
        if encoding == "bad":
            at = draw(st.integers(0, len(data)))
            return (
                data[:at] + draw(st.sampled_from([b"\xff", b"\xc3", b"\xed\xa0\x80"])) + data[at:]
            )
        return data
    return text.encode(encoding, "replace")


def check_trial_invariants(trial: Trial) -> None:
    """What every trial the reader returns satisfies (docs/trial-format.md)."""
    n = len(trial)
    assert n >= MIN_SAMPLES
    floats = [trial.time_s, trial.thigh_angle_deg, trial.grf]
    if trial.thigh_velocity_deg_s is not None:
        floats.append(trial.thigh_velocity_deg_s)
    for values in floats:
        assert values.dtype == np.float64
        assert len(values) == n
        assert np.all(np.isfinite(values))
    low, high = THIGH_ANGLE_RANGE_DEG
    assert np.all((trial.thigh_angle_deg >= low) & (trial.thigh_angle_deg <= high))
    dt = np.diff(trial.time_s)
    assert np.all(np.isfinite(dt))
    assert np.all(dt > 0)
    assert math.isfinite(trial.sample_rate_hz)
    assert trial.sample_rate_hz > 0
    for codes in (trial.mode, trial.fsm_mode):
        if codes is not None:
            assert len(codes) == n
            assert set(codes.tolist()) <= {UNLABELLED, *range(len(MODES))}
    if "sample_rate_hz" in trial.metadata:  # agrees with the samples (loosely: rounding)
        measured_hz = (n - 1) / trial.duration_s
        assert math.isclose(float(trial.metadata["sample_rate_hz"]), measured_hz, rel_tol=0.5)
    if "leg" in trial.metadata:
        assert trial.metadata["leg"] in LEGS


def check_trial_error(exc: TrialFormatError, name: str, text: str) -> None:
    """The documented error: a message, the file's name, a line of the file, a column or None."""
    assert exc.message
    assert exc.path == name
    assert str(exc).startswith(name)
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    assert exc.line is None or 1 <= exc.line <= len(lines), (exc.line, len(lines))
    assert exc.column is None or exc.column in COLUMNS or exc.column in text


def check_parsed(text: str, name: str) -> bool:
    """Parse ``text``: a valid trial that writes and reads back identically (True), or the error."""
    try:
        trial = parse_trial(text, name=name)
    except TrialFormatError as exc:
        check_trial_error(exc, name, text)
        return False
    check_trial_invariants(trial)
    again = parse_trial(format_trial(trial), name=name)
    for column in ("time_s", "thigh_angle_deg", "grf", "thigh_velocity_deg_s", "mode", "fsm_mode"):
        before, after = getattr(trial, column), getattr(again, column)
        assert (before is None) == (after is None), column
        assert np.array_equal(before, after), column
    assert dict(again.metadata) == dict(trial.metadata)
    return True


# ---- chunks -----------------------------------------------------------------------------


def exo1(
    t0: float,
    rate: float,
    columns: list[list[float]],
    codes: list[int] | None,
    *,
    magic: bytes = b"EXO1",
    n: int | None = None,
    flags: int | None = None,
) -> bytes:
    """An EXO1 body (docs/api.md) whose header fields may lie about the columns that follow."""
    count = len(columns[0]) if n is None else n
    if flags is None:
        flags = (1 if len(columns) == 3 else 0) | (2 if codes is not None else 0)
    body = struct.pack("<4sIddB", magic, count, t0, rate, flags)
    for values in columns:
        body += struct.pack(f"<{len(values)}f", *values)
    if codes is not None:
        body += struct.pack(f"<{len(codes)}b", *codes)
    return body


def _f32(x: float) -> float:
    return float(np.float32(x)) if math.isfinite(x) and abs(x) < 3.4e38 else x


@st.composite
def hostile_exo1(draw: st.DrawFn, *, t0: float = 0.0) -> bytes:
    """An EXO1 body: valid, then 0–2 corruptions of its header, values or length."""
    n = draw(st.integers(1, 40))
    low, high = THIGH_ANGLE_RANGE_DEG
    angle = draw(st.lists(st.floats(low, high, width=32), min_size=n, max_size=n))
    grf = draw(st.lists(st.floats(-1e4, 1e4, width=32), min_size=n, max_size=n))
    columns = [angle, grf]
    if draw(st.booleans()):
        columns.append(draw(st.lists(st.floats(-1e3, 1e3, width=32), min_size=n, max_size=n)))
    codes = draw(st.none() | st.lists(st.integers(-1, 3), min_size=n, max_size=n))
    fields: dict[str, Any] = {"t0": t0, "rate": RATE_HZ}
    cut: int | None = None
    extra = b""
    for _ in range(draw(st.integers(0, 2))):
        kind = draw(st.sampled_from(["header", "value", "code", "cut", "extra", "magic"]))
        if kind == "header":
            name = draw(st.sampled_from(["t0", "rate", "n", "flags"]))
            if name in ("t0", "rate"):
                fields[name] = draw(st.sampled_from(HOSTILE_FLOATS))
            elif name == "n":
                fields["n"] = draw(st.sampled_from([0, n - 1, n + 1, 100_000, 100_001, 2**32 - 1]))
            else:
                fields["flags"] = draw(st.integers(0, 255))
        elif kind == "value":
            column = draw(st.sampled_from(columns))
            column[draw(st.integers(0, n - 1))] = _f32(draw(st.sampled_from(F32_SPECIALS)))
        elif kind == "code":
            if codes is not None:
                codes[draw(st.integers(0, n - 1))] = draw(st.integers(-128, 127))
        elif kind == "cut":
            cut = draw(st.integers(0, 25 + 9 * n))
        elif kind == "extra":
            extra = draw(st.binary(min_size=1, max_size=12))
        else:
            fields["magic"] = draw(st.sampled_from([b"EXO2", b"exo1", b"\x00\x00\x00\x00", b"EXO"]))
    body = exo1(
        fields["t0"],
        fields["rate"],
        columns,
        codes,
        magic=fields.get("magic", b"EXO1"),
        n=fields.get("n"),
        flags=fields.get("flags"),
    )
    body += extra
    return body if cut is None else body[:cut]


@st.composite
def hostile_chunk_json(draw: st.DrawFn, *, t0: float = 0.0) -> bytes:
    """A JSON chunk body: valid, then 0–2 corruptions of its fields, tokens or bytes."""
    n = draw(st.integers(1, 30))
    low, high = THIGH_ANGLE_RANGE_DEG
    fields: dict[str, str] = {
        "t0": repr(t0),
        "sample_rate_hz": repr(RATE_HZ),
        "thigh_angle_deg": json.dumps(draw(st.lists(st.floats(low, high), min_size=n, max_size=n))),
        "grf": json.dumps(draw(st.lists(st.floats(-1e4, 1e4), min_size=n, max_size=n))),
    }
    if draw(st.booleans()):
        fsm = st.sampled_from([*MODE_NAMES, None])
        fields["fsm_mode"] = json.dumps(draw(st.lists(fsm, min_size=n, max_size=n)))
    if draw(st.booleans()):
        velocity = st.lists(st.floats(-1e3, 1e3), min_size=n, max_size=n)
        fields["thigh_velocity_deg_s"] = json.dumps(draw(velocity))
    raw: bytes | None = None
    for _ in range(draw(st.integers(0, 2))):
        kind = draw(st.sampled_from(["token", "element", "drop", "extra", "ragged", "bytes"]))
        name = draw(st.sampled_from(sorted(fields)))
        if kind == "token":
            fields[name] = draw(st.sampled_from(HOSTILE_JSON))
        elif kind == "element" and fields[name].startswith("["):
            values = fields[name][1:-1].split(", ")
            values[draw(st.integers(0, len(values) - 1))] = draw(st.sampled_from(HOSTILE_JSON))
            fields[name] = "[" + ", ".join(values) + "]"
        elif kind == "drop":
            del fields[name]
        elif kind == "extra":
            fields[draw(st.sampled_from(["seq", "trial_id", "time_offset_s", "T0", "\x00"]))] = "1"
        elif kind == "ragged" and fields[name].startswith("[") and fields[name] != "[]":
            fields[name] = fields[name].rpartition(",")[0] + "]" if "," in fields[name] else "[]"
        elif kind == "bytes":
            raw = draw(st.sampled_from([b"", b"\xef\xbb\xbf", b"\xff", b"\x00", b"{", b"]"]))
    body = ("{" + ", ".join(f"{json.dumps(k)}: {v}" for k, v in fields.items()) + "}").encode()
    if raw is not None:
        at = draw(st.integers(0, len(body)))
        body = body[:at] + raw + body[at:]
    return body


@st.composite
def hostile_label_json(draw: st.DrawFn, *, edit: bool = False) -> bytes:
    """A label body (to create, or the changes of an edit): valid, then 0–2 corrupted fields."""
    fields: dict[str, str] = {
        "t_s": repr(draw(st.floats(0, 1e4))),
        "mode": json.dumps(draw(st.sampled_from(MODE_NAMES))),
    }
    if not edit:  # an edit cannot change it: sent, it is refused as an unknown field
        fields["client_id"] = json.dumps(draw(st.text(min_size=1, max_size=64)))
    elif draw(st.booleans()):
        del fields[draw(st.sampled_from(sorted(fields)))]
    if draw(st.booleans()):
        fields["latency_correction_s"] = repr(draw(st.floats(0, 10)))
    for _ in range(draw(st.sampled_from([0, 0, 1, 2]))):  # a third stays valid
        name = draw(st.sampled_from([*sorted(fields), "latency_correction_s", "client_id", "x"]))
        choice = draw(st.sampled_from(["token", "text", "drop"]))
        if choice == "drop":
            fields.pop(name, None)
        elif choice == "token":
            fields[name] = draw(st.sampled_from(HOSTILE_JSON))
        else:
            hostile = st.sampled_from(HOSTILE_TEXT) | st.text(max_size=70)
            fields[name] = json.dumps(draw(hostile), ensure_ascii=draw(st.booleans()))
    return ("{" + ", ".join(f"{json.dumps(k)}: {v}" for k, v in fields.items()) + "}").encode()


def check_encoded(encoded: ingest.EncodedChunk) -> None:
    """What every accepted chunk satisfies, and that its payload decodes to its values."""
    chunk = encoded.chunk
    n = chunk.n_samples
    assert 1 <= n <= MAX_CHUNK_SAMPLES
    assert math.isfinite(chunk.t0_s)
    assert 0 < chunk.sample_rate_hz <= 100_000
    assert math.isfinite(chunk.t0_s + (n - 1) / chunk.sample_rate_hz)  # the last sample's time
    for values in chunk.columns.values():
        assert len(values) == n
        assert values.dtype == np.float32
        assert np.all(np.isfinite(values))
    angle = chunk.columns["thigh_angle_deg"]
    assert np.all((angle >= -90) & (angle <= 180))
    if "fsm_mode" in chunk.columns:
        assert set(chunk.columns["fsm_mode"].tolist()) <= {-1.0, 0.0, 1.0, 2.0, 3.0}
    row = SampleChunkRow(
        n_samples=n,
        t0_s=chunk.t0_s,
        sample_rate_hz=chunk.sample_rate_hz,
        columns=chunks.stored_columns(chunk.columns),
        payload=encoded.payload,
    )
    decoded = chunks.decode_chunk(row)
    for name, values in chunk.columns.items():
        assert np.array_equal(decoded[name], values), name
    assert np.all(np.isfinite(decoded["time_s"]))
    assert encoded.content_hash == chunks.content_hash(
        chunk.t0_s, chunk.sample_rate_hz, chunk.columns
    )


def check_decoded(media_type: str, body: bytes) -> bool:
    """Decode and check a body: a valid chunk (True) or the documented 422."""
    try:
        encoded = ingest.encode(parse_chunk(media_type, body), seq=0)
    except InvalidInputError as exc:
        check_refusal(exc)
        return False
    check_encoded(encoded)
    return True


def check_refusal(exc: InvalidInputError) -> None:
    """The documented refusal: 422 with a sentence."""
    assert exc.status_code == 422
    assert exc.message.endswith("."), exc.message
