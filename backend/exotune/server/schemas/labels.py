"""Observer labels: a mode change at a (latency-corrected) time, idempotent by ``client_id``."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import Field, model_validator

from ...core.types import Mode
from .common import InputModel, OutputModel


class LabelCreate(InputModel):
    """A new label: the raw press time and the observer's latency correction."""

    t_s: float = Field(description="Raw press time (s), server time base.")
    mode: Mode = Field(strict=False)  # from its JSON string (strict would want the enum)
    client_id: str = Field(
        min_length=1,
        max_length=64,
        pattern=r"^[^\x00-\x1f\x7f]+$",  # no control characters (PostgreSQL refuses NUL)
        description="Chosen by the client; a retry sends the same. No control characters.",
    )
    latency_correction_s: float = Field(
        default=0.0, ge=0, le=10, description="Observer reaction latency (s), subtracted."
    )


class LabelUpdate(InputModel):
    """Changes to a label: only the fields sent change; the corrected time is recomputed."""

    t_s: float | None = Field(default=None, description="New raw press time (s).")
    mode: Mode | None = Field(default=None, strict=False)
    latency_correction_s: float | None = Field(default=None, ge=0, le=10)

    @model_validator(mode="after")
    def _not_null(self) -> LabelUpdate:
        for name in self.model_fields_set:
            if getattr(self, name) is None:
                raise ValueError(f"{name} cannot be null")
        return self


class LabelOut(OutputModel):
    """A label: raw press time, latency correction and the corrected time evaluation uses."""

    id: int
    trial_id: int
    client_id: str
    mode: Mode
    pressed_t_s: float
    latency_correction_s: float
    corrected_t_s: float = Field(validation_alias="t_s")
    created_by: int | None
    created_at: datetime
    deleted_at: datetime | None


class LabelEditOut(OutputModel):
    """One entry of a label's history: who changed it when, and its values before and after."""

    at: datetime
    action: Literal["created", "updated", "deleted"]
    actor_id: int | None
    actor_email: str | None = Field(description="The actor's email; null when actor_id is.")
    before: dict[str, Any] | None = Field(description="null for the creation.")
    after: dict[str, Any] | None
