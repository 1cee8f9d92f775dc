"""Find a folder's recorded files and import them all: a per-file report for dry runs."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from .mapping import ColumnMapping
from .read import read_recording
from .results import FileResult, Problem


@dataclass(frozen=True, eq=False)
class ImportReport:
    """The result of importing several files: one :class:`FileResult` per file, in order."""

    files: tuple[FileResult, ...]

    @property
    def ok(self) -> bool:
        """True when there is at least one file and every file gave a trial."""
        return bool(self.files) and all(f.ok for f in self.files)

    @property
    def problems(self) -> list[Problem]:
        """Every problem of every file, in file order."""
        return [p for f in self.files for p in f.problems]


def find_files(root: Path, patterns: Sequence[str], *, recursive: bool) -> list[Path]:
    """Files under ``root`` matching any of ``patterns``, sorted by relative path."""
    found = {
        path
        for pattern in patterns
        for path in (root.rglob(pattern) if recursive else root.glob(pattern))
        if path.is_file()
    }
    return sorted(found, key=lambda p: p.relative_to(root).as_posix())


def scan_folder(
    root: Path, mapping: ColumnMapping, *, leg: str | None = None, subject: str | None = None
) -> ImportReport:
    """Read every file of ``root`` matching the mapping's ``files`` (recursively if it says so).

    Files are named by their path relative to ``root`` (with '/'), in sorted order.
    """
    results = []
    for path in find_files(root, mapping.files, recursive=mapping.recursive):
        name = path.relative_to(root).as_posix()
        try:
            data = path.read_bytes()
        except OSError as exc:
            problem = Problem(name, None, None, f"cannot read the file ({exc.strerror or exc})")
            results.append(FileResult(name, None, (problem,)))
            continue
        results.append(read_recording(data, name=name, mapping=mapping, leg=leg, subject=subject))
    return ImportReport(tuple(results))
