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

    name: str = Field(description="The uploaded file's name (not stored).")
    sha256: str = Field(
        description="SHA-256 of the file's bytes: stored in the trial's audit entry, it traces "
        "the trial to its file (exotune keeps no file names; they may hold a person's name)."
    )
    trial_id: int | None = Field(description="The trial the file became; null in a dry run.")
    samples: int = Field(description="Samples of the trial (after resampling).")
    labels: int = Field(description="Ground-truth labels (one per change of mode).")
    sample_rate_hz: float | None = Field(
        description="Detected rate: 1 / the median interval (exotune files), 1 / the mean "
        "interval without gaps (recordings read with a mapping)."
    )
    jitter: float | None = Field(
        description="Largest interval deviation from the median, as a fraction of it."
    )
    resampled: bool
    problems: list[ImportProblemOut] = Field(
        description="What stops the import (nothing is stored while any file has one)."
    )
    warnings: list[ImportProblemOut] = Field(
        description="What the plausibility checks found that does not stop the import: a "
        "NaN run bridged, a stuck stretch, a drifting rate, a GRF with no loaded phase "
        "(docs/import.md)."
    )


class TrialImportOut(OutputModel):
    """The files of an import and the trials stored (none in a dry run)."""

    dry_run: bool
    trials: list[TrialOut]
    files: list[ImportedFileOut]

    @classmethod
    def build(
        cls,
        report: ImportReport,
        summaries: Sequence[Mapping[str, Any]],
        *,
        dry_run: bool,
        digests: Sequence[str],
        trial_ids: Sequence[int | None],
    ) -> TrialImportOut:
        """The response from an import's report, its files' digests and trials, and the
        stored trials' summaries."""
        files = [
            ImportedFileOut(
                name=f.name,
                sha256=digest,
                trial_id=trial_id,
                samples=f.samples,
                labels=f.labels,
                sample_rate_hz=f.sample_rate_hz,
                jitter=f.jitter,
                resampled=f.resampled,
                problems=[
                    ImportProblemOut(line=p.line, column=p.column, message=p.message)
                    for p in f.problems
                ],
                warnings=[
                    ImportProblemOut(line=p.line, column=p.column, message=p.message)
                    for p in f.warnings
                ],
            )
            for f, digest, trial_id in zip(report.files, digests, trial_ids, strict=True)
        ]
        trials = [TrialOut.model_validate(s) for s in summaries]
        return cls(dry_run=dry_run, trials=trials, files=files)
