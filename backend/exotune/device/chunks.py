"""Chunks of samples as the device uploads them: the binary EXO1 body (docs/api.md)."""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from ..core.types import MODE_CODES, UNLABELLED, Mode

MAGIC = b"EXO1"
CONTENT_TYPE = "application/octet-stream"
#: Which set judged a binary chunk's samples (JSON; the JSON body's ``thresholds_in_force``).
IN_FORCE_HEADER = "X-Exotune-Thresholds-In-Force"
_HEADER = struct.Struct("<4sIddB")


def encode_exo1(
    *,
    t0_s: float,
    sample_rate_hz: float,
    thigh_angle_deg: Sequence[float],
    grf: Sequence[float],
    thigh_velocity_deg_s: Sequence[float] | None = None,
    fsm_codes: Sequence[int] | None = None,
) -> bytes:
    """The EXO1 body: header, float32 angle and GRF, optional float32 velocity, int8 modes."""
    n = len(thigh_angle_deg)
    if n == 0:
        raise ValueError("a chunk needs at least one sample")
    columns = [grf] + [c for c in (thigh_velocity_deg_s, fsm_codes) if c is not None]
    if any(len(c) != n for c in columns):
        raise ValueError("every column of a chunk must have the same length")
    flags = (1 if thigh_velocity_deg_s is not None else 0) | (2 if fsm_codes is not None else 0)
    body = _HEADER.pack(MAGIC, n, t0_s, sample_rate_hz, flags)
    body += struct.pack(f"<{n}f", *thigh_angle_deg) + struct.pack(f"<{n}f", *grf)
    if thigh_velocity_deg_s is not None:
        body += struct.pack(f"<{n}f", *thigh_velocity_deg_s)
    if fsm_codes is not None:
        body += struct.pack(f"<{n}b", *fsm_codes)
    return body


def decode_exo1_header(body: bytes) -> tuple[int, float, float, int]:
    """``(n, t0_s, sample_rate_hz, flags)`` of an EXO1 body (for messages and tests)."""
    magic, n, t0, rate, flags = _HEADER.unpack_from(body)
    if magic != MAGIC:
        raise ValueError("not an EXO1 body")
    return int(n), float(t0), float(rate), int(flags)


def mode_code(mode: Mode | None) -> int:
    """The EXO1 code of an FSM mode (−1 for none)."""
    return UNLABELLED if mode is None else MODE_CODES[mode]


@dataclass
class ChunkBuffer:
    """Samples of one trial collected until a chunk is full.

    ``t0_s`` is the first sample's time in the server's time base. Velocity is kept only
    if every sample of the chunk has one (the EXO1 column is all or nothing).
    """

    trial_id: int
    sample_rate_hz: float
    #: What judged every sample of the chunk (``thresholds_in_force``; a switch closes a chunk).
    in_force: dict[str, Any] | None = None
    t0_s: float | None = None
    angle: list[float] = field(default_factory=list)
    grf: list[float] = field(default_factory=list)
    velocity: list[float | None] = field(default_factory=list)
    modes: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.angle)

    def add(
        self,
        server_time_s: float,
        thigh_angle_deg: float,
        grf: float,
        thigh_velocity_deg_s: float | None,
        mode: Mode | None,
    ) -> None:
        """Append one sample (its time matters only for the first of a chunk)."""
        if self.t0_s is None:
            self.t0_s = server_time_s
        self.angle.append(thigh_angle_deg)
        self.grf.append(grf)
        self.velocity.append(thigh_velocity_deg_s)
        self.modes.append(mode_code(mode))

    def encode(self) -> bytes:
        """The EXO1 body of the samples collected."""
        if self.t0_s is None:
            raise ValueError("an empty chunk cannot be encoded")
        velocity = self.velocity
        has_velocity = all(v is not None for v in velocity)
        return encode_exo1(
            t0_s=self.t0_s,
            sample_rate_hz=self.sample_rate_hz,
            thigh_angle_deg=self.angle,
            grf=self.grf,
            thigh_velocity_deg_s=[float(v) for v in velocity if v is not None]
            if has_velocity
            else None,
            fsm_codes=self.modes,
        )
