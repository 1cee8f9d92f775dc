"""What reading a file gives: the trial or the problems, and what the file looked like."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..trial import ModeArray, Trial
from ..trialio.errors import located
from ..types import UNLABELLED

#: Problems kept per file; the rest are counted in one last problem.
MAX_PROBLEMS_PER_FILE = 1000


@dataclass(frozen=True, slots=True)
class Problem:
    """One problem of one file: where (line and column, when known) and what."""

    file: str
    line: int | None
    column: str | None
    message: str

    def __str__(self) -> str:
        return located(self.file, self.line, self.column, self.message)


@dataclass(frozen=True, eq=False)
class FileResult:
    """What importing one file gave: the trial (None when any problem), and the problems.

    ``warnings`` are what the plausibility checks found that does not stop the import
    (``docs/import.md``, "Plausibility checks"): reported with the file, never hidden.
    """

    name: str
    trial: Trial | None
    problems: tuple[Problem, ...]
    sample_rate_hz: float | None = None
    jitter: float | None = None
    resampled: bool = False
    samples: int = 0
    labels: int = 0
    warnings: tuple[Problem, ...] = ()

    @property
    def ok(self) -> bool:
        """True when the file gave a trial without problems."""
        return self.trial is not None and not self.problems


def label_count(mode: ModeArray | None) -> int:
    """Number of ground-truth labels a mode array gives: one per change of labelled mode."""
    if mode is None:
        return 0
    codes = mode[mode != UNLABELLED]
    return int(len(codes) and 1 + np.count_nonzero(codes[1:] != codes[:-1]))


@dataclass
class _Collector:
    name: str
    problems: list[Problem] = field(default_factory=list)
    warnings: list[Problem] = field(default_factory=list)
    dropped: int = 0

    def add(self, line: int | None, column: str | None, message: str) -> None:
        if len(self.problems) < MAX_PROBLEMS_PER_FILE:
            self.problems.append(Problem(self.name, line, column, message))
        else:
            self.dropped += 1

    def warn(self, line: int | None, column: str | None, message: str) -> None:
        self.warnings.append(Problem(self.name, line, column, message))

    def sorted_warnings(self) -> tuple[Problem, ...]:
        return tuple(sorted(self.warnings, key=_by_line))

    def result(self, **kwargs: object) -> FileResult:
        # By line, whatever order the checks ran in (file-wide problems, no line, first).
        problems = sorted(self.problems, key=_by_line)
        if self.dropped:
            problems.append(
                Problem(self.name, None, None, f"… and {self.dropped} more problems not listed")
            )
        return FileResult(
            self.name,
            None,
            tuple(problems),
            warnings=self.sorted_warnings(),
            **kwargs,  # type: ignore[arg-type]
        )


def _by_line(problem: Problem) -> int:
    return -1 if problem.line is None else problem.line
