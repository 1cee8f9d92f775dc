"""Subjects: pseudonymous codes, never names."""

from __future__ import annotations

from datetime import datetime

from pydantic import Field, model_validator

from .common import Code, ExoModel, InputModel, OutputModel, Text

# Physiological ranges (a newborn to the heaviest adults): the body mass converts a GRF in
# %BW, so a typo such as 1e-300 kg would store a GRF of zeros (docs/import.md).
_height = Field(default=None, ge=40, le=250, description="Body height in cm, 40-250.")
_weight = Field(default=None, ge=2, le=500, description="Body mass in kg, 2-500.")
_notes = Field(default=None, max_length=4000, description="Free text; no identifying data.")


class SubjectCreate(InputModel):
    """A new subject."""

    code: Code
    exo_model: ExoModel
    height_cm: float | None = _height
    weight_kg: float | None = _weight
    notes: Text | None = _notes


class SubjectUpdate(InputModel):
    """Changes to a subject: only the fields sent are changed; ``null`` clears an optional one."""

    code: Code | None = None
    exo_model: ExoModel | None = None
    height_cm: float | None = _height
    weight_kg: float | None = _weight
    notes: Text | None = _notes

    @model_validator(mode="after")
    def _required_fields_not_null(self) -> SubjectUpdate:
        for name in ("code", "exo_model"):
            if name in self.model_fields_set and getattr(self, name) is None:
                raise ValueError(f"{name} cannot be null")
        return self


class SubjectAccuracyOut(OutputModel):
    """The accuracy of what the subject's device runs, over every labelled trial (docs/api.md)."""

    set: str = Field(description="`approved` (the approved set) or `table_i` (the defaults).")
    version: int | None = Field(description="The approved set's version (null for Table I).")
    accuracy: float | None = Field(
        description="Labelled transitions detected, in per cent (null: none labelled)."
    )
    detected: int
    labelled: int = Field(description="Labelled transitions over those trials.")
    trials: int = Field(description="Labelled trials evaluated (those with every chunk).")
    false_switches: int = Field(description="FSM mode changes that match no labelled transition.")
    per_min: float | None = Field(description="False switches per minute of labelled time.")
    wrong_mode_s: float = Field(description="Labelled time the FSM spent in another mode (s).")
    wrong_mode_pct: float | None


class SubjectOut(OutputModel):
    """A subject as the API shows it."""

    id: int
    code: str
    exo_model: str
    height_cm: float | None
    weight_kg: float | None
    notes: str | None
    created_at: datetime

    last_session_at: datetime | None = Field(description="Start of the newest session.")
    last_trial_at: datetime | None = Field(
        default=None, description="Start of the newest trial (recorded or imported)."
    )
    trial_count: int = Field(description="Trials in all its sessions.")
    labelled_trial_count: int = Field(description="Trials with at least one label not deleted.")
    approved_version: int | None = Field(description="Version of the approved threshold set.")
    approved_set_id: int | None
    approved_accuracy: float | None = Field(
        description="The approving job's overall accuracy (0–1) on its own evaluation trials, "
        "from the set's metrics; `accuracy` is the subject's accuracy over all labelled trials."
    )
    accuracy: SubjectAccuracyOut | None = Field(
        default=None,
        description="What the device runs (approved set, else Table I) over every labelled "
        "trial: detected / labelled, false switches, time in a wrong mode; null without any.",
    )
    proposed_count: int = Field(description="Threshold sets awaiting approval.")


class SubjectTrialOut(OutputModel):
    """A trial as listed for its subject: its session, number, counts."""

    id: int
    session_id: int
    number: int
    status: str
    name: str | None
    sample_rate_hz: float | None
    started_at: datetime
    stopped_at: datetime | None
    sample_count: int
    label_count: int
