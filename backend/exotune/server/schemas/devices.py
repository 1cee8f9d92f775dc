"""Devices: the token is shown once, at creation or rotation; only its hash is stored."""

from __future__ import annotations

from datetime import datetime

from pydantic import Field

from .common import Code, ExoModel, InputModel, OutputModel


class DeviceCreate(InputModel):
    """A new device."""

    serial: Code
    exo_model: ExoModel


class DeviceOut(OutputModel):
    """A device as the API shows it (never its token)."""

    id: int
    serial: str
    exo_model: str
    created_at: datetime
    token_rotated_at: datetime
    last_seen_at: datetime | None


class DeviceWithToken(DeviceOut):
    """A device with its new token: the only time the token is shown."""

    token: str = Field(
        description="Bearer token of the device; store it now, it is not shown again."
    )
