"""Frames of the chunk stream (``WebSocket /api/v1/device/stream``, docs/device-channel.md).

A device streams each chunk as one WebSocket message and the server answers each with an
ack naming the chunk's trial and seq. A binary message is a small header and the chunk's
EXO1 body (the body of ``PUT …/chunks/{seq}``)::

    offset  size  field (little-endian)
    0       4     magic b"EXS1"
    4       4     trial_id, uint32
    8       4     seq, uint32
    12      2     length n of thresholds_in_force, uint16 (0: none)
    14      n     thresholds_in_force, UTF-8 JSON (the X-Exotune-Thresholds-In-Force header)
    14 + n  …     the EXO1 body

A text message is the JSON body of the PUT with ``trial_id`` and ``seq`` added.
"""

from __future__ import annotations

import struct

FRAME_MAGIC = b"EXS1"
_FRAME_HEADER = struct.Struct("<4sIIH")
FRAME_HEADER_BYTES = _FRAME_HEADER.size  # 14
STREAM_PATH = "/api/v1/device/stream"


class FrameError(ValueError):
    """A binary frame whose header cannot be read (no trial or seq to answer to)."""


def encode_frame(trial_id: int, seq: int, body: bytes, in_force: str | None = None) -> bytes:
    """The binary frame of an EXO1 body."""
    extra = b"" if in_force is None else in_force.encode("utf-8")
    return _FRAME_HEADER.pack(FRAME_MAGIC, trial_id, seq, len(extra)) + extra + body


def decode_frame(frame: bytes) -> tuple[int, int, bytes | None, bytes]:
    """``(trial_id, seq, in_force, body)`` of a binary frame, or ``FrameError``.

    ``in_force`` is left as bytes: the server checks it like the PUT's header (422).
    """
    if len(frame) < FRAME_HEADER_BYTES:
        raise FrameError(
            f"A binary frame starts with a {FRAME_HEADER_BYTES}-byte header; "
            f"this one has {len(frame)} bytes."
        )
    magic, trial_id, seq, n_extra = _FRAME_HEADER.unpack_from(frame)
    if magic != FRAME_MAGIC:
        raise FrameError(f"A binary frame starts with {FRAME_MAGIC!r}, not {magic!r}.")
    end = FRAME_HEADER_BYTES + n_extra
    if len(frame) < end:
        raise FrameError("The frame is shorter than its thresholds_in_force length says.")
    in_force = frame[FRAME_HEADER_BYTES:end] if n_extra else None
    return int(trial_id), int(seq), in_force, frame[end:]
