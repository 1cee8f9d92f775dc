"""Personalization runs (docs/personalization.md): the request and the run as the API shows it."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import Field

from .common import InputModel, OutputModel

MAX_BUDGET = 500


class RunCreate(InputModel):
    """Start a run on a session: the pairs, the method and how much BO may search."""

    # At most the three pairs (plus a spare for "all"); each name short: a 422 quotes the input.
    pairs: list[Annotated[str, Field(max_length=32)]] | Annotated[str, Field(max_length=32)] = (
        Field(
            default=["all"],
            max_length=4,
            description='Pairs to tune, e.g. ["W-SD/SD-W"]; "all" (or ["all"]) is the three.',
            examples=[["W-SD/SD-W"], "all"],
        )
    )
    method: str = Field(default="bo", max_length=8, description="bo (default), gsa or sba.")
    budget_per_pair: int = Field(
        default=30, ge=2, le=MAX_BUDGET, description="BO evaluations per pair, whole run."
    )
    step_iterations: int = Field(
        default=10,
        ge=2,
        le=MAX_BUDGET,
        description="New BO evaluations per pair per step (the first step tries the current "
        "thresholds and the statistics-based estimate, so at least 2).",
    )
    quiet_s: float = Field(
        default=20.0,
        ge=0.1,
        le=3600.0,
        description="A stopped trial whose labels did not change for this long is complete.",
    )


class PersonalizationRef(OutputModel):
    """The run and step whose tuning job proposed a threshold set."""

    run_id: int
    step: int


class CandidateOut(OutputModel):
    """The run's candidate: the newest step's proposed set."""

    set_id: int
    version: int
    step: int | None
    thresholds: dict[str, float]


class StartedFromOut(OutputModel):
    """The thresholds a run started from: the approved set then, or the Table I defaults."""

    set_id: int | None
    version: int | None
    thresholds: dict[str, float]


class StepOut(OutputModel):
    """One step: the tuning job over the labelled trials so far and what it proposed."""

    number: int
    job_id: int | None
    job_status: str | None
    trial_ids: list[int]
    created_at: datetime
    set_id: int | None
    thresholds: dict[str, float] | None
    best_j: dict[str, float | None] = Field(
        description="Pair → J of the step's best point on the trials it trained on (J sums "
        "over every sample of every trial, so it grows as trials are added)."
    )
    best_j_per_trial: dict[str, float | None] = Field(
        description="Pair → best_j divided by the number of trials the step trained on: "
        "comparable across steps (the run page's convergence)."
    )
    changed: dict[str, list[float]] = Field(
        description="Transition → [before, after] for each threshold the step changed "
        "(before: the candidate before the step, else the thresholds the run started from)."
    )
    reason: str = Field(description="The job's verdict reason, why no set, or its error.")
    evaluations: dict[str, int] = Field(description="Pair → points in the step's BO history.")


class RunOut(OutputModel):
    """A personalization run with its steps."""

    id: int
    session_id: int
    subject_id: int
    subject_code: str
    method: str
    pairs: list[str]
    budget_per_pair: int
    step_iterations: int
    quiet_s: float
    status: Literal["active", "ended"]
    end_reason: Literal["approved", "stopped", "budget", "session_ended"] | None
    created_by_email: str | None
    created_at: datetime
    ended_at: datetime | None
    waiting_for: str = Field(description="What the run waits for, in one sentence.")
    evaluations: dict[str, int] = Field(description="Pair → BO points so far (budget spent).")
    candidate: CandidateOut | None
    started_from: StartedFromOut | None = Field(
        description="The set approved when the run started (what its steps tune from and the "
        "scoreboard's 'approved'), or the Table I defaults (set_id and version null)."
    )
    steps: list[StepOut]
