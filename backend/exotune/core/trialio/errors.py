"""The error every problem with a trial file is reported as."""

from __future__ import annotations


class TrialFormatError(ValueError):
    """A trial file (or text) is not a valid exotune trial.

    Attributes
    ----------
    path
        File path or name of the text, as given to the reader.
    line
        1-based line number in the file, or None when the problem has no line.
    column
        Column name the problem is in, or None.
    message
        What is wrong, without the location prefix.
    """

    def __init__(
        self, message: str, *, path: str, line: int | None = None, column: str | None = None
    ) -> None:
        self.message = message
        self.path = path
        self.line = line
        self.column = column
        super().__init__(str(self))

    def __str__(self) -> str:
        return located(self.path, self.line, self.column, self.message)

    def __reduce__(self) -> tuple[object, ...]:
        return (_restore_error, (type(self), self.message, self.path, self.line, self.column))


def located(path: str, line: int | None, column: str | None, message: str) -> str:
    """``path, line N, column C: message``, with the parts that are known."""
    where = [path]
    if line is not None:
        where.append(f"line {line}")
    if column is not None:
        where.append(f"column {column}")
    return f"{', '.join(where)}: {message}"


def _restore_error(
    cls: type[TrialFormatError], message: str, path: str, line: int | None, column: str | None
) -> TrialFormatError:
    return cls(message, path=path, line=line, column=column)
