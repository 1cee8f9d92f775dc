"""Exploration trials: a proposed set signed for one trial only (docs/api.md)."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field

from .common import InputModel


class ExploreIn(InputModel):
    """The session whose next trial runs the set, the signer's password, and the time limit."""

    session_id: int = Field(ge=1)
    password: str = Field(min_length=1, max_length=1024)
    max_duration_s: int = Field(
        default=300,
        ge=10,
        le=900,
        description="The device reverts to the approved set after this long at the latest.",
    )


class GrantChunks(BaseModel):
    """The trial's stored chunks by what the device reported was in force."""

    exploration: int = Field(description="Judged by this grant's single-trial document.")
    other: int = Field(description="Judged by another set (the approved one, after a revert).")
    unreported: int = Field(description="Chunks without thresholds_in_force.")


class GrantOut(BaseModel):
    """An exploration grant and where it is in its life."""

    id: int
    threshold_set_id: int
    threshold_set_version: int = Field(description="The version of that set (its subject's).")
    session_id: int
    trial_id: int | None = Field(description="The trial it is bound to, once that started.")
    status: str = Field(description="pending, in_force, done, revoked or expired.")
    max_duration_s: int
    granted_by_email: str | None
    granted_at: datetime
    started_at: datetime | None
    not_after: datetime | None
    ended_at: datetime | None
    end_reason: str | None
    document_hash: str | None = Field(
        description="SHA-256 of the signed single-trial document (what chunks report)."
    )
    chunks: GrantChunks
