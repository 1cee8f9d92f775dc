"""Threshold sets: a manual proposal, an approval (signature), a rejection, a set as shown."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal, get_args

from pydantic import Field

from .common import InputModel, OutputModel, Text
from .personalization import PersonalizationRef


class ThresholdSetCreate(InputModel):
    """``{thresholds: {W-S: …}}`` over the subject's current set, or a full threshold document."""

    thresholds: dict[str, float] = Field(
        description="Transition → threshold (deg, deg/s for S-W and W-S).",
        examples=[{"W-SD": 7.5, "SD-W": 7.0}],
    )
    exo_model: str | None = Field(default=None, max_length=32)
    thr_band_deg: list[float] | None = Field(default=None, min_length=2, max_length=2)
    detector: dict[str, Any] | None = None


#: What an approval's signature can mean (21 CFR 11.50: the meaning is part of the record);
#: a fixed list, so that the trail says one of a few things a reviewer can rely on.
SignatureMeaning = Literal[
    "approved for use", "approved for a supervised trial", "reviewed and approved"
]
SIGNATURE_MEANINGS: tuple[str, ...] = get_args(SignatureMeaning)


class ApprovalIn(InputModel):
    """The approving clinician's password (an electronic signature) and its meaning.

    ``approve_despite`` acknowledges, phrase by phrase, what a set that is not offered for
    approval is approved despite: exactly the set's ``metrics.approve_despite``.
    """

    password: str = Field(min_length=1, max_length=1024)
    meaning: SignatureMeaning = Field(
        description="What the signature means, one of a fixed list (issue 17).",
        examples=["approved for use"],
    )
    approve_despite: list[Annotated[str, Field(min_length=1, max_length=500)]] | None = Field(
        default=None,
        max_length=32,
        description=(
            "Only for a set that is not offered (metrics.offered false): every phrase of its "
            "metrics.approve_despite, in any order; a partial or stale list is refused (409)."
        ),
        examples=[["loses 1 of 3 W-S detection(s)", "adds 2 false switch(es)"]],
    )


class RejectionIn(InputModel):
    """Why the set is rejected."""

    reason: Text = Field(min_length=1, max_length=255)


class ThresholdSetOut(OutputModel):
    """One version of a subject's thresholds."""

    id: int
    subject_id: int
    version: int
    status: str
    source_method: str
    tuning_job_id: int | None
    thresholds: dict[str, Any] = Field(validation_alias="document")
    metrics: dict[str, Any]
    created_by: int | None
    created_by_email: str | None = Field(
        description="Email of the user who proposed it (null when a tuning job proposed it)."
    )
    created_at: datetime
    decided_by: int | None
    decided_by_email: str | None = Field(
        description="Email of the user who approved or rejected it (null until decided)."
    )
    decided_at: datetime | None
    meaning: str | None = Field(validation_alias="decision_meaning")
    personalization: PersonalizationRef | None = Field(
        default=None, description="The personalization run and step that proposed it, if any."
    )
