"""The device twin (docs/device-channel.md, section 2): signing key, state, reported state."""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, AwareDatetime, BaseModel, Field, Strict, model_validator

from .common import InputModel, Text

# Strict(False): from its ISO 8601 JSON string, also in the strict request bodies.
UtcTime = Annotated[AwareDatetime, Strict(False), AfterValidator(lambda at: at.astimezone(UTC))]
Sha256Hex = Annotated[str, Field(pattern=r"^[0-9a-f]{64}$", description="SHA-256, lowercase hex.")]


class SigningKeyOut(BaseModel):
    """The public half of the key that signs threshold documents."""

    algorithm: Literal["Ed25519"]
    key_id: str = Field(description="First 16 hex digits of the SHA-256 of the raw public key.")
    public_key: str = Field(description="The raw 32-byte public key, base64.")
    pem: str = Field(description="The public key as PEM (SubjectPublicKeyInfo).")


class ActiveTrialOut(BaseModel):
    """The session's recording trial."""

    id: int
    session_id: int
    number: int


class DesiredOut(BaseModel):
    """What the server wants the device to run."""

    threshold_set: dict[str, Any] | None = Field(
        description="The signed threshold document (docs/device-channel.md, section 1), or null."
    )
    session_id: int | None
    active_trial: ActiveTrialOut | None
    exploration: dict[str, Any] | None = Field(
        default=None,
        description="Only while an exploration trial records: the signed single-trial "
        "document of the set granted for it (docs/device-channel.md, section 4); absent else.",
    )


class TwinOut(BaseModel):
    """The device twin: desired state (ETag) and the state the device last reported."""

    device_serial: str
    desired: DesiredOut
    reported: dict[str, Any] | None = Field(
        description="The last report as sent, with received_at; null before the first."
    )
    server_time: datetime


class DocumentRejection(InputModel):
    """A threshold document the device refused to apply, and why."""

    version: int | None = Field(default=None, ge=0)
    reason: Text = Field(min_length=1, max_length=1000)
    at: UtcTime


class ExplorationReport(InputModel):
    """The single-trial document the device holds now or last (docs/device-channel.md §4)."""

    trial_id: int = Field(ge=1)
    threshold_set_id: int | None = Field(default=None, ge=1)
    document_hash: Sha256Hex
    status: Literal["pending", "in_force", "reverting", "ended"]
    applied_at: UtcTime | None = None
    ended_at: UtcTime | None = None
    end_reason: Text | None = Field(default=None, max_length=1000)


class ReportIn(InputModel):
    """The device's own state: what it applied, what it records, what it rejected."""

    applied_version: int | None = Field(
        default=None, ge=0, description="0: the exoskeleton's signed Table I defaults."
    )
    applied_document_hash: Sha256Hex | None = None
    applied_at: UtcTime | None = None
    recording_trial_id: int | None = Field(default=None, ge=1)
    firmware: Text = Field(min_length=1, max_length=128)
    battery_pct: float | None = Field(default=None, ge=0, le=100)
    rejected: DocumentRejection | None = None
    clock_offset_s: float | None = None
    dead_letter_chunks: int | None = Field(
        default=None,
        ge=0,
        description="Chunks the server refused for good (409/422), kept on the device.",
    )
    exploration: ExplorationReport | None = None

    @model_validator(mode="after")
    def _version_with_hash(self) -> ReportIn:
        if (self.applied_version is None) != (self.applied_document_hash is None):
            raise ValueError(
                "applied_version and applied_document_hash go together: send both or neither"
            )
        return self


class ReportOut(BaseModel):
    """The stored report: as sent, with the server time it arrived."""

    applied_version: int | None
    applied_document_hash: str | None
    applied_at: datetime | None
    recording_trial_id: int | None
    firmware: str
    battery_pct: float | None
    rejected: dict[str, Any] | None
    clock_offset_s: float | None
    dead_letter_chunks: int | None = None
    exploration: dict[str, Any] | None = None
    received_at: datetime
