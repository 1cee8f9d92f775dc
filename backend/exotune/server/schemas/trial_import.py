"""The response of ``POST /sessions/{id}/trials/import`` (one shape for every case)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from pydantic import Field

from ...core.recordings import ImportReport
from .common import OutputModel
from .trials import TrialOut


class ImportProblemOut(OutputModel):
    """One problem of one file."""

    line: int | None = Field(description="1-based line of the file, or null.")
    column: str | None = Field(description="The column, or null.")
    message: str


class ImportedFileOut(OutputModel):
    """What one file gave (or would give, in a dry run)."""

    name: str
    samples: int = Field(description="Samples of the trial (after resampling).")
    labels: int = Field(description="Ground-truth labels (one per change of mode).")
    sample_rate_hz: float | None = Field(description="Detected rate: 1 / median interval.")
    jitter: float | None = Field(
        description="Largest interval deviation from the median, as a fraction of it."
    )
    resampled: bool
    problems: list[ImportProblemOut]


class TrialImportOut(OutputModel):
    """The files of an import and the trials stored (none in a dry run)."""

    dry_run: bool
    trials: list[TrialOut]
    files: list[ImportedFileOut]

    @classmethod
    def build(
        cls, report: ImportReport, summaries: Sequence[Mapping[str, Any]], *, dry_run: bool
    ) -> TrialImportOut:
        """The response from an import's report and the stored trials' summaries."""
        files = [
            ImportedFileOut(
                name=f.name,
                samples=f.samples,
                labels=f.labels,
                sample_rate_hz=f.sample_rate_hz,
                jitter=f.jitter,
                resampled=f.resampled,
                problems=[
                    ImportProblemOut(line=p.line, column=p.column, message=p.message)
                    for p in f.problems
                ],
            )
            for f in report.files
        ]
        trials = [TrialOut.model_validate(s) for s in summaries]
        return cls(dry_run=dry_run, trials=trials, files=files)
