"""Compact sample chunks: float32 little-endian columns in a zlib stream, hashed by value.

Payload: ``zlib(column_0 ‖ column_1 ‖ …)``, each column ``n`` float32 little-endian
values in the order of ``columns`` (a device's chunks as stored blocks, ``DEVICE_LEVEL``;
imported ones compressed). Mode columns (``fsm_mode``) hold mode codes
(``Mode.code``; -1 for none), which float32 represents exactly.

``content_hash`` is the SHA-256 of the *decoded values*, not of the request text or
of the compressed bytes: ``b"exotune-chunk-1" ‖ float64 t0 ‖ float64 rate ‖ uint32 n ‖
",".join(columns) ‖ the uncompressed payload``. A JSON and a binary upload of the same
float32 values therefore have the same hash, whatever the JSON spelling.

Times are never stored as float32 (UNIX seconds would lose milliseconds): a sample's
time is ``t0 + i / sample_rate_hz`` in float64, plus the optional float32 column
``time_offset_s`` (relative to that) for imported files whose clock was not exactly uniform.
"""

from __future__ import annotations

import hashlib
import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from ...core.trialio import THIGH_ANGLE_RANGE_DEG
from ...core.types import UNLABELLED, Mode
from ..errors import InvalidInputError
from ..schemas.trials import MAX_CHUNK_SAMPLES, MAX_SAMPLE_RATE_HZ, ChunkIn

Array = npt.NDArray[np.float32]

REQUIRED = ("thigh_angle_deg", "grf")
OPTIONAL = ("thigh_velocity_deg_s", "fsm_mode", "time_offset_s")
COLUMN_ORDER = REQUIRED + OPTIONAL
_DTYPE = np.dtype("<f4")
_FLOAT32_MAX = float(np.finfo(np.float32).max)
_HASH_PREFIX = b"exotune-chunk-1"

BINARY_MAGIC = b"EXO1"
BINARY_HEADER = struct.Struct("<4sIddB")  # magic, n, t0, sample_rate_hz, flags
FLAG_VELOCITY = 0x01
FLAG_FSM = 0x02


@dataclass(frozen=True)
class ChunkData:
    """A validated chunk: start time, rate and float32 columns of equal length."""

    t0_s: float
    sample_rate_hz: float
    columns: dict[str, Array]
    #: What the device reported in force for these samples (not part of the content hash).
    thresholds_in_force: dict[str, Any] | None = None

    @property
    def n_samples(self) -> int:
        """How many samples the chunk holds."""
        return len(self.columns["thigh_angle_deg"])


@dataclass(frozen=True)
class EncodedChunk:
    """A checked chunk ready to insert: its compressed payload and the hash of its values."""

    chunk: ChunkData
    payload: bytes
    content_hash: str


class StoredValues(Protocol):
    """What decoding needs of a chunk: a row of ``sample_chunks``, or one about to be."""

    @property
    def t0_s(self) -> float: ...
    @property
    def sample_rate_hz(self) -> float: ...
    @property
    def n_samples(self) -> int: ...
    @property
    def columns(self) -> list[str]: ...
    @property
    def payload(self) -> bytes: ...


def content_hash(t0_s: float, sample_rate_hz: float, columns: Mapping[str, Array]) -> str:
    """The SHA-256 of a chunk's decoded values (see the module docstring)."""
    return _raw_hash(t0_s, sample_rate_hz, *_packed(columns))


def _packed(arrays: Mapping[str, Array]) -> tuple[int, list[str], bytes]:
    """``(n, names, raw)``: the samples per column, the stored names, the payload's bytes."""
    names = stored_columns(arrays)
    n = len(arrays[names[0]]) if names else 0
    return n, names, b"".join(np.asarray(arrays[name], dtype=_DTYPE).tobytes() for name in names)


def _raw_hash(t0_s: float, sample_rate_hz: float, n: int, names: list[str], raw: bytes) -> str:
    digest = hashlib.sha256(_HASH_PREFIX)
    digest.update(struct.pack("<ddI", t0_s, sample_rate_hz, n))
    digest.update(",".join(names).encode("ascii"))
    digest.update(raw)
    return digest.hexdigest()


#: zlib level of a device's chunk: stored blocks, no compression. The float32 samples of a
#: 0.1 s chunk (800 bytes) shrink by a quarter at level 1, for ~40 µs of CPU per chunk: a
#: fifth of the chunk stream's work per chunk (docs/benchmarks.md, "Streaming ingestion").
#: The payload stays a zlib stream, decoded as any other.
DEVICE_LEVEL = 0
#: zlib level of an imported trial's chunks (not on the hot path).
IMPORT_LEVEL = 1


def encode_chunk(
    arrays: Mapping[str, Array], *, t0_s: float, sample_rate_hz: float, level: int = IMPORT_LEVEL
) -> tuple[bytes, str]:
    """Compress float32 columns into a payload; return it with the hash of its values."""
    n, names, raw = _packed(arrays)
    return zlib.compress(raw, level), _raw_hash(t0_s, sample_rate_hz, n, names, raw)


def stored_columns(arrays: Mapping[str, Array]) -> list[str]:
    """The names ``encode_chunk`` stores, in payload order."""
    return [name for name in COLUMN_ORDER if name in arrays]


def decode_chunk(row: StoredValues) -> dict[str, npt.NDArray[np.floating]]:
    """The columns of a stored chunk, plus its float64 ``time_s``."""
    values = np.frombuffer(zlib.decompress(row.payload), dtype=_DTYPE)
    n = row.n_samples
    out: dict[str, npt.NDArray[np.floating]] = {
        name: values[i * n : (i + 1) * n] for i, name in enumerate(row.columns)
    }
    time_s = row.t0_s + np.arange(n, dtype=np.float64) / row.sample_rate_hz
    offset = out.pop("time_offset_s", None)
    out["time_s"] = time_s if offset is None else time_s + offset.astype(np.float64)
    return out


def check_chunk(chunk: ChunkData) -> ChunkData:
    """Refuse empty, ragged, non-finite or out-of-range chunks (422)."""
    n = chunk.n_samples
    if n == 0:
        raise InvalidInputError("The chunk is empty: send at least one sample.")
    if n > MAX_CHUNK_SAMPLES:
        raise InvalidInputError(f"The chunk has {n} samples; at most {MAX_CHUNK_SAMPLES}.")
    if not np.isfinite(chunk.t0_s) or not (np.isfinite(chunk.sample_rate_hz)):
        raise InvalidInputError("t0 and sample_rate_hz must be finite numbers.")
    if not 0 < chunk.sample_rate_hz <= MAX_SAMPLE_RATE_HZ:  # the binary body skips ChunkIn
        raise InvalidInputError(
            f"sample_rate_hz must be greater than 0 and at most {MAX_SAMPLE_RATE_HZ:g}."
        )
    if not np.isfinite(chunk.t0_s + (n - 1) / chunk.sample_rate_hz):
        raise InvalidInputError("The chunk's last sample time (t0 + (n - 1) / rate) is not finite.")
    for name, values in chunk.columns.items():
        if len(values) != n:
            raise InvalidInputError(
                f"'{name}' has {len(values)} samples but 'thigh_angle_deg' has {n}: "
                "every column must have the same length."
            )
        finite = np.isfinite(values)
        if not finite.all():  # the index is looked for only then (the hot path: ingestion)
            bad = int(np.flatnonzero(~finite)[0])
            raise InvalidInputError(f"'{name}' has a non-finite value at index {bad}.")
    low, high = THIGH_ANGLE_RANGE_DEG
    angle = chunk.columns["thigh_angle_deg"]
    if angle.min() < low or angle.max() > high:
        i = int(np.flatnonzero((angle < low) | (angle > high))[0])
        raise InvalidInputError(
            f"'thigh_angle_deg' at index {i} is {float(angle[i]):g}, "
            f"outside [{low:g}, {high:g}] degrees."
        )
    return chunk


def _mode_codes(modes: list[Mode | None]) -> Array:
    return np.array([UNLABELLED if m is None else m.code for m in modes], dtype=_DTYPE)


def float32_column(name: str, values: Sequence[float] | npt.NDArray[np.floating]) -> Array:
    """Finite values as float32, or 422 for one beyond float32's range (it would become inf)."""
    as_float64 = np.asarray(values, dtype=np.float64)
    too_large = np.flatnonzero(np.abs(as_float64) > _FLOAT32_MAX)
    if len(too_large):
        i = int(too_large[0])
        raise InvalidInputError(
            f"'{name}' at index {i} is {float(as_float64[i]):g}, beyond the float32 range "
            f"(±{_FLOAT32_MAX:.3g}) samples are stored in."
        )
    return as_float64.astype(_DTYPE)


def from_json(body: ChunkIn) -> ChunkData:
    """A chunk from its (already parsed) JSON body."""
    columns = {
        "thigh_angle_deg": float32_column("thigh_angle_deg", body.thigh_angle_deg),
        "grf": float32_column("grf", body.grf),
    }
    if body.thigh_velocity_deg_s is not None:
        columns["thigh_velocity_deg_s"] = float32_column(
            "thigh_velocity_deg_s", body.thigh_velocity_deg_s
        )
    if body.fsm_mode is not None:
        columns["fsm_mode"] = _mode_codes(body.fsm_mode)
    in_force = body.thresholds_in_force
    return ChunkData(
        body.t0,
        body.sample_rate_hz,
        columns,
        None if in_force is None else in_force.model_dump(),
    )


def from_binary(body: bytes) -> ChunkData:
    """A chunk from the compact binary body (layout in docs/api.md)."""
    if len(body) < BINARY_HEADER.size:
        raise InvalidInputError(
            f"The binary body is {len(body)} bytes; its header alone is {BINARY_HEADER.size}."
        )
    magic, n, t0_s, rate, flags = BINARY_HEADER.unpack_from(body)
    if magic != BINARY_MAGIC:
        raise InvalidInputError(f"The binary body must start with {BINARY_MAGIC!r}, not {magic!r}.")
    if flags & ~(FLAG_VELOCITY | FLAG_FSM):
        raise InvalidInputError(f"Unknown flag bits 0x{flags:02x} in the binary header.")
    if n > MAX_CHUNK_SAMPLES:
        raise InvalidInputError(f"The chunk has {n} samples; at most {MAX_CHUNK_SAMPLES}.")
    names = ["thigh_angle_deg", "grf"] + (["thigh_velocity_deg_s"] if flags & FLAG_VELOCITY else [])
    expected = BINARY_HEADER.size + 4 * n * len(names) + (n if flags & FLAG_FSM else 0)
    if len(body) != expected:
        raise InvalidInputError(
            f"The binary body is {len(body)} bytes; a header announcing {n} samples "
            f"and flags 0x{flags:02x} needs exactly {expected}."
        )
    offset = BINARY_HEADER.size
    columns: dict[str, Array] = {}
    for name in names:
        columns[name] = np.frombuffer(body, dtype=_DTYPE, count=n, offset=offset)
        offset += 4 * n
    if flags & FLAG_FSM:
        codes = np.frombuffer(body, dtype=np.int8, count=n, offset=offset)
        unknown = np.flatnonzero((codes < UNLABELLED) | (codes >= len(Mode)))
        if len(unknown):
            raise InvalidInputError(
                f"'fsm_mode' code {int(codes[unknown[0]])} at index {int(unknown[0])} is not "
                f"a mode (0..{len(Mode) - 1}, or -1 for none)."
            )
        columns["fsm_mode"] = codes.astype(_DTYPE)
    return ChunkData(float(t0_s), float(rate), columns)
