"""The scoreboard of a personalization run (services/scoreboard.py; docs/api.md)."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel


class Totals(BaseModel):
    """A set's numbers, summed (core.accuracy's names)."""

    detected: int
    missed: int
    labelled: int
    false_switches: int
    wrong_mode_s: float
    labelled_s: float


class ScoreRow(Totals):
    """One set on one trial."""

    role: Literal["approved", "candidate"]
    set_id: int | None
    trained_on: bool


class ScoreboardTrial(BaseModel):
    """A trial of the run's session and each set's row on it (none while it has no labels)."""

    trial_id: int
    number: int
    status: str
    labelled: bool
    rows: list[ScoreRow]


class ApprovedRef(BaseModel):
    """The subject's approved set (both null: the Table I defaults)."""

    set_id: int | None
    version: int | None


class CandidateRef(BaseModel):
    """The run's candidate and the step that proposed it."""

    set_id: int
    version: int
    step: int | None


class Unseen(BaseModel):
    """The labelled trials the candidate did not train on, and both sets' totals there."""

    trial_ids: list[int]
    approved: Totals
    candidate: Totals


class LiveVerdict(BaseModel):
    """``core.tuning.proof.judge_untrained`` on the unseen trials (approved vs candidate)."""

    offered: bool
    reason: str
    basis: str
    regressions: list[str]
    gains: list[str]


class EarlierCandidate(BaseModel):
    """A candidate a later step replaced, still proposed: its proof on its own unseen trials."""

    set_id: int
    version: int
    step: int | None
    unseen: Unseen
    verdict: LiveVerdict
    ready_to_sign: bool


class ScoreboardOut(BaseModel):
    """The run's scoreboard."""

    run_id: int
    approved: ApprovedRef
    candidate: CandidateRef | None
    trials: list[ScoreboardTrial]
    unseen: Unseen
    verdict: LiveVerdict | None
    ready_to_sign: bool
    earlier_candidates: list[EarlierCandidate]
