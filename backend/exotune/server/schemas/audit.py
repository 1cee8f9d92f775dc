"""Audit log entries."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from .common import OutputModel


class AuditEventOut(OutputModel):
    """One entry of the hash-chained audit log."""

    id: int
    at: datetime
    actor: str
    action: str
    entity_type: str
    entity_id: str | None
    before: dict[str, Any] | None
    after: dict[str, Any] | None
    prev_hash: str
    hash: str
