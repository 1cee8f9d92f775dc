"""Tuning jobs: the request and the job as the API shows it."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import Field

from .common import InputModel, OutputModel


class TuningJobCreate(InputModel):
    """A tuning request: method, pair and (optionally) the trial split and BO settings."""

    method: str = Field(max_length=8, description="sba, bo or gsa.", examples=["bo"])
    pair: str = Field(
        max_length=16,
        description='The pair to tune, e.g. W-SD; "all" tunes the three one after another.',
        examples=["W-SD", "all"],
    )
    train_trial_ids: list[int] | None = Field(default=None, max_length=1000)
    eval_trial_ids: list[int] | None = Field(default=None, max_length=1000)
    iterations: int = Field(default=30, ge=1, le=500, description="BO evaluations.")
    seed: int = Field(default=0, ge=0, le=2**31 - 1)


class TuningJobOut(OutputModel):
    """A job: status, progress, trace so far (BO observations), result, error, staleness."""

    id: int
    subject_id: int
    subject_code: str | None = Field(None, description="The subject's pseudonymous code.")
    method: str
    pair: str
    params: dict[str, Any]
    status: str
    progress: dict[str, Any]
    trace: list[dict[str, Any]]
    result: dict[str, Any] | None
    error: str | None
    label_revisions: dict[str, Any]
    stale: bool
    cancel_requested: bool
    created_by: int | None
    created_by_email: str | None = Field(description="Email of the user who started the job.")
    created_at: datetime
    started_at: datetime | None
    heartbeat_at: datetime | None
    finished_at: datetime | None
