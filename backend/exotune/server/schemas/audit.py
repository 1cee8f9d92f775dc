"""Audit log entries."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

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
    # Resolved by the server, not part of the hashed entry (services/audit_context.py).
    subject_id: int | None = Field(None, description="The subject the entry concerns.")
    subject_code: str | None = Field(None, description="That subject's pseudonymous code.")
    trial_id: int | None = Field(None, description="The trial it concerns (trial, label).")
    tuning_job_id: int | None = Field(
        None, description="The tuning job it concerns (job, the set a job proposed)."
    )


class AuditActionOut(OutputModel):
    """An action the audit log holds."""

    action: str
    entries: int = Field(description="How many entries have this action.")
    login: bool = Field(description="A routine login entry, left out by include_logins=false.")


class AuditVerifyOut(OutputModel):
    """The result of walking the audit chain."""

    ok: bool = Field(description="True when every entry matches its hash and its predecessor.")
    entries: int = Field(description="Entries intact (before the broken one, if any).")
    detail: str = Field(description="A sentence saying what was found.")
    broken_id: int | None = Field(description="Id of the first entry that does not match.")
    head_hash: str = Field(description="Hash of the last intact entry: keep it elsewhere.")
