"""Sessions, trials, sample chunks and the server clock."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from ...core.types import Mode
from .common import InputModel, OutputModel

MAX_CHUNK_SAMPLES = 100_000
MAX_SAMPLE_RATE_HZ = 100_000.0


class SessionCreate(InputModel):
    """A new visit of a subject, optionally with the device that will stream its trials."""

    subject_id: int
    device_id: int | None = None


class TrialBrief(OutputModel):
    """A trial as listed in its session."""

    id: int
    number: int
    status: str


class SessionOut(OutputModel):
    """A session and its trials."""

    id: int
    subject_id: int
    device_id: int | None
    created_by: int
    started_at: datetime
    ended_at: datetime | None
    trials: list[TrialBrief] = []


class SessionListItem(OutputModel):
    """A session as listed: its subject's code, its device's serial and how many trials."""

    id: int
    subject_id: int
    subject_code: str
    device_id: int | None
    device_serial: str | None
    created_by: int
    started_at: datetime
    ended_at: datetime | None
    trial_count: int


class SeqRange(OutputModel):
    """Received chunk seqs ``first`` … ``last`` (inclusive), without a gap."""

    first: int
    last: int


class TrialOut(OutputModel):
    """A trial's metadata: status, what was received (and what is missing), labels."""

    id: int
    session_id: int
    number: int
    status: str
    name: str | None
    sample_rate_hz: float | None
    file_metadata: dict[str, Any]
    label_revision: int
    started_at: datetime
    stopped_at: datetime | None
    labels_done_at: datetime | None = Field(
        default=None, description="When an observer marked the trial's labels complete."
    )
    time_origin_s: float | None = Field(
        default=None,
        description="Where the trial's times count from, in its samples' time base (s): a live "
        "trial's start (or its first sample, if earlier), an imported trial's first sample (or "
        "the start its file names). The dashboard, exports and report show times from here.",
    )
    chunk_count: int = 0
    sample_count: int = 0
    received_seqs: list[SeqRange] = []
    missing_seqs: list[int] = Field(
        default=[],
        description="Seqs below the highest received one that never arrived (the first 10 000).",
    )
    label_count: int = 0


class SamplesOut(OutputModel):
    """A trial's samples in seq order, possibly decimated; optional columns may be null."""

    trial_id: int
    sample_rate_hz: float | None
    n_samples: int = Field(description="Samples stored (before decimation).")
    step: int = Field(description="Every step-th sample is returned.")
    time_s: list[float | None]
    thigh_angle_deg: list[float | None]
    grf: list[float | None]
    thigh_velocity_deg_s: list[float | None] | None = None
    fsm_mode: list[Mode | None] | None = None


class InForceIn(InputModel):
    """Which set judged a chunk's samples, as the device reports it (``thresholds_in_force``)."""

    threshold_set_id: int | None = Field(default=None, ge=1)
    document_hash: str | None = Field(default=None, pattern=r"^[0-9a-f]{64}$")
    single_trial: bool = False


class ChunkIn(InputModel):
    """One chunk a device uploads (JSON body of ``PUT /device/trials/{id}/chunks/{seq}``)."""

    t0: float = Field(description="Time of the first sample, server time base (s).")
    sample_rate_hz: float = Field(gt=0, le=MAX_SAMPLE_RATE_HZ)
    thigh_angle_deg: list[float] = Field(max_length=MAX_CHUNK_SAMPLES)
    grf: list[float] = Field(max_length=MAX_CHUNK_SAMPLES)
    thigh_velocity_deg_s: list[float] | None = Field(default=None, max_length=MAX_CHUNK_SAMPLES)
    fsm_mode: list[Mode | None] | None = Field(default=None, max_length=MAX_CHUNK_SAMPLES)
    thresholds_in_force: InForceIn | None = Field(
        default=None,
        description="Which set judged these samples (the binary body: the "
        "X-Exotune-Thresholds-In-Force header, the same JSON).",
    )


class StreamChunkIn(ChunkIn):
    """A chunk as a text frame of ``/device/stream``: the PUT's JSON body, its trial and seq."""

    trial_id: int
    seq: int


class ChunkOut(OutputModel):
    """A stored chunk (as acknowledged to the device)."""

    trial_id: int
    seq: int
    n_samples: int
    t0_s: float
    sample_rate_hz: float
    content_hash: str
    received_at: datetime


class TimeOut(OutputModel):
    """The server clock, for NTP-style offset estimation."""

    server_time_s: float = Field(description="UNIX time in seconds.")
    iso: str
