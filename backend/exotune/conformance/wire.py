"""What the kit sees on the wire, and what it serves: the twin, reports, chunks, faults.

One :class:`Wire` is shared by the kit's HTTP app (which writes it from the server thread)
and the scenario (which changes the desired state and waits on what the device does).
Chunks are parsed and checked by the server's own code (``api.ingest.parse_chunk``,
``services.ingest.encode``: the content hash), never by a second parser.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from enum import StrEnum
from typing import Any

from ..server.errors import AppError
from ..server.services.twin import etag_of

TRIAL_ID = 1
SESSION_ID = 1


class Fault(StrEnum):
    """What the kit does to a chunk's first upload after storing it."""

    BUSY = "503 with Retry-After"
    DROP = "connection dropped before the answer"


@dataclass(frozen=True)
class Report:
    """One ``POST /device/state/reported`` as the kit took it."""

    at_s: float  # time.monotonic()
    body: dict[str, Any]


@dataclass(frozen=True)
class StoredChunk:
    """A chunk as first stored: its raw body and header, and what the server parser read."""

    seq: int
    media_type: str
    body: bytes
    in_force_header: str | None
    in_force: dict[str, Any] | None
    t0_s: float
    sample_rate_hz: float
    n_samples: int
    thigh_angle_deg: list[float]
    grf: list[float]
    fsm_mode: list[int] | None  # mode codes, -1 unlabelled; None: the chunk has no column
    content_hash: str
    at_s: float


@dataclass(frozen=True)
class Upload:
    """One chunk upload attempt and the kit's answer."""

    at_s: float
    trial_id: int
    seq: int
    status: int
    identical: bool | None  # a re-send: byte for byte the stored chunk?
    fault: Fault | None = None
    detail: str = ""


@dataclass
class Wire:
    """The kit's state, guarded by one condition (the server thread notifies on each change)."""

    token: str
    serial: str
    public_info: dict[str, str]
    desired: dict[str, Any] = field(
        default_factory=lambda: {"threshold_set": None, "session_id": None, "active_trial": None}
    )
    polls: int = 0
    reports: list[Report] = field(default_factory=list)
    refused_reports: list[str] = field(default_factory=list)  # why each 422 report was refused
    chunks: dict[int, StoredChunk] = field(default_factory=dict)
    uploads: list[Upload] = field(default_factory=list)
    faults: dict[int, Fault] = field(default_factory=dict)
    recording: bool = False
    changed: threading.Condition = field(default_factory=threading.Condition)
    generation: int = 0  # bumped at every change of ``desired``

    # ----- the scenario's side ---------------------------------------------------------

    def serve(self, threshold_set: dict[str, Any] | None) -> None:
        """Put ``threshold_set`` in the twin's desired state (the long-poll answers at once)."""
        with self.changed:
            self.desired = self.desired | {"threshold_set": threshold_set}
            self._bump()

    def set_recording(self, recording: bool) -> None:
        """Start (or stop) the kit's one trial."""
        trial = {"id": TRIAL_ID, "session_id": SESSION_ID, "number": 1}
        with self.changed:
            self.recording = recording
            self.desired = self.desired | {
                "session_id": SESSION_ID,
                "active_trial": trial if recording else None,
            }
            self._bump()

    def wait_for(self, predicate: Callable[[], Any], timeout_s: float) -> Any:
        """Wait until ``predicate()`` (called under the lock) is truthy; its value, or None."""
        deadline = time.monotonic() + timeout_s
        with self.changed:
            while True:
                found = predicate()
                left = deadline - time.monotonic()
                if found or left <= 0:
                    return found or None
                self.changed.wait(min(left, 0.25))

    def _bump(self) -> None:
        self.generation += 1
        self.changed.notify_all()

    # ----- the server's side -----------------------------------------------------------

    def twin(self, *, count: bool = True) -> tuple[dict[str, Any], str, int]:
        """The twin's answer, its ETag and the generation it is of (``count``: a new poll)."""
        with self.changed:
            if count:
                self.polls += 1
                self.changed.notify_all()
            reported = self.reports[-1].body if self.reports else None
            body = {
                "device_serial": self.serial,
                "desired": self.desired,
                "reported": reported,
                "server_time": iso(time.time()),
            }
            return body, etag_of(self.desired), self.generation

    def take_report(self, body: dict[str, Any]) -> dict[str, Any]:
        """Record a (validated) report; the stored form."""
        stored = body | {"received_at": iso(time.time())}
        with self.changed:
            self.reports.append(Report(time.monotonic(), stored))
            self.changed.notify_all()
        return stored

    def refuse_report(self, detail: str) -> None:
        """Note a report the server's ``ReportIn`` refused (422)."""
        with self.changed:
            self.refused_reports.append(detail)
            self.changed.notify_all()

    def take_chunk(
        self,
        trial_id: int,
        seq: int,
        media_type: str,
        body: bytes,
        in_force_header: str | None,
    ) -> tuple[Upload, StoredChunk | None]:
        """Judge one upload like the server would (201, 200, 404, 409, 415, 422)."""
        now = time.monotonic()
        if trial_id != TRIAL_ID:
            return self._upload(now, trial_id, seq, 404, f"No trial {trial_id} here."), None
        try:
            stored = _parsed(seq, media_type, body, in_force_header, now)
        except AppError as exc:
            return self._upload(now, trial_id, seq, exc.status_code, exc.message), None
        with self.changed:
            before = self.chunks.get(seq)
            if before is not None:
                identical = before.body == body and before.in_force_header == in_force_header
                same = before.content_hash == stored.content_hash
                status, detail = (200, "") if same else (409, _CONFLICT.format(seq=seq))
                upload = Upload(now, trial_id, seq, status, identical, detail=detail)
            elif not self.recording:
                detail = f"Trial {trial_id} is not recording: it takes no new chunk."
                upload = Upload(now, trial_id, seq, 409, None, detail=detail)
            else:
                self.chunks[seq] = stored
                upload = Upload(now, trial_id, seq, 201, None, fault=self.faults.pop(seq, None))
            self.uploads.append(upload)
            self.changed.notify_all()
        return upload, self.chunks.get(seq)

    def _upload(self, now: float, trial_id: int, seq: int, status: int, detail: str) -> Upload:
        upload = Upload(now, trial_id, seq, status, None, detail=detail)
        with self.changed:
            self.uploads.append(upload)
            self.changed.notify_all()
        return upload


_CONFLICT = "Chunk {seq} of trial 1 is already stored with different samples."


def _parsed(
    seq: int, media_type: str, body: bytes, in_force_header: str | None, now: float
) -> StoredChunk:
    """The server's parse and checks of a chunk body (AppError: 415, 422)."""
    from ..server.api.ingest import parse_chunk  # the server's HTTP layer, on first chunk
    from ..server.services.ingest import encode

    chunk = parse_chunk(media_type, body, in_force_header)
    encoded = encode(chunk, seq=seq)
    modes = chunk.columns.get("fsm_mode")
    return StoredChunk(
        seq=seq,
        media_type=media_type,
        body=body,
        in_force_header=in_force_header,
        in_force=chunk.thresholds_in_force,
        t0_s=chunk.t0_s,
        sample_rate_hz=chunk.sample_rate_hz,
        n_samples=chunk.n_samples,
        thigh_angle_deg=[float(v) for v in chunk.columns["thigh_angle_deg"]],
        grf=[float(v) for v in chunk.columns["grf"]],
        fsm_mode=None if modes is None else [int(v) for v in modes],
        content_hash=encoded.content_hash,
        at_s=now,
    )


def iso(t_s: float) -> str:
    """UNIX seconds as UTC ISO 8601 with a ``Z``."""
    return datetime.fromtimestamp(t_s, UTC).isoformat().replace("+00:00", "Z")
