"""Devices: the token is shown once, at creation or rotation; only its hash is stored."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, Field

from .common import Code, ExoModel, InputModel, OutputModel
from .twin import ActiveTrialOut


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


class ExplorationServedOut(BaseModel):
    """The single-trial document the twin serves a device now (an exploration trial records)."""

    threshold_set_id: int
    version: int = Field(description="The version of the set the device runs for the trial.")
    trial_id: int
    not_after: datetime = Field(description="The device reverts to the approved set by then.")
    document_hash: str = Field(description="What the device reports once it holds it.")


class DeviceListItem(DeviceOut):
    """A device as listed: also whether it runs what the server wants (the device twin)."""

    desired_version: int | None = Field(
        description="Version of the threshold set the device should run (null: none)."
    )
    applied_version: int | None = Field(description="The version the device reports applied.")
    in_sync: bool = Field(
        description="The document the device reports applied is the desired one (by hash); "
        "with nothing desired, the device reports nothing applied."
    )
    online: bool = Field(description="The device was seen within the last 90 s.")
    active_trial: ActiveTrialOut | None
    last_rejection: dict[str, Any] | None = Field(
        description="The last threshold document the device rejected: version, reason, at."
    )
    exploration_desired: ExplorationServedOut | None = Field(
        description="The single-trial document served now (null: no exploration trial records)."
    )
    exploration_reported: dict[str, Any] | None = Field(
        description="The single-trial document the device reports holding now or last: "
        "trial_id, threshold_set_id, document_hash, status (pending, in_force, reverting, "
        "ended), applied_at, ended_at, end_reason."
    )
