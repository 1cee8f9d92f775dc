"""Subject codes and device serials from outside the API, and text the server writes out.

The API checks a code with ``CODE_PATTERN`` (schemas/common.py) before anything stores it;
a subject zip, a trial file's ``subject`` line, a CLI option and a database filled by an
older exotune are checked here with the same pattern. A code that passes has no path
separator, no line break, no quote and no leading ``.``, ``=``, ``+``, ``-`` or ``@``, so it
is safe in a file name, a header and a CSV cell; the helpers below are for codes that may
not have passed (stored before the check existed).
"""

from __future__ import annotations

import re

from ..errors import ConflictError, InvalidInputError
from ..schemas.common import CODE_HINT, CODE_PATTERN

_CODE = re.compile(CODE_PATTERN)
#: Characters that make a spreadsheet read a cell as a formula (OWASP, "CSV Injection").
FORMULA_STARTS = ("=", "+", "-", "@", "\t", "\r")
_NUMBER = re.compile(r"-?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?")


def is_code(value: object) -> bool:
    """True when ``value`` is a code the API accepts (a whole-string match, no line break)."""
    return isinstance(value, str) and _CODE.fullmatch(value) is not None


def shown(value: str, limit: int = 70) -> str:
    """``value`` quoted for a one-line message: repr (line breaks escaped), cut at ``limit``."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def require_code(value: str, *, what: str, kind: str = "subject code") -> str:
    """``value`` if it is a valid code, else a 422: "<what> '…' is not a <kind> (the rule)"."""
    if not is_code(value):
        raise InvalidInputError(f"{what} {shown(value)} is not a {kind} ({CODE_HINT}).")
    return value


def exportable_code(code: str, *, subject_id: int) -> str:
    """A stored subject's code, if files may carry it; else a 409 saying how to fix it."""
    if not is_code(code):
        raise ConflictError(
            f"Subject {subject_id} has the code {shown(code)}, which exotune no longer accepts "
            f"({CODE_HINT}); it was stored by an older version. Rename the subject "
            f"(PATCH /api/v1/subjects/{subject_id} with a new code) and export again."
        )
    return code


def spreadsheet_cell(text: str) -> str:
    """A CSV cell a spreadsheet shows as text, on one line.

    OWASP's rule for CSV injection: a leading ``'`` before ``= + - @``, tab or CR. A number
    (``-4.32``, ``1e-05``) is left alone: it is read as a number, never as a formula, and
    the files must load in R and pandas as numbers. A line break becomes the two characters
    ``\\r`` or ``\\n``: Python's csv module quotes a cell with LF but not one with a lone CR,
    which a spreadsheet would take for the end of the row.
    """
    cell = "'" + text if _is_formula(text) else text
    return cell.replace("\r", "\\r").replace("\n", "\\n")


def spreadsheet_line(text: str) -> str:
    """Free text on one line (a trial file's metadata value), each comma-separated part
    neutralised as a cell: a spreadsheet splits the line at its commas and unquotes a part."""
    return ",".join("'" + part if _is_formula(part.lstrip(' "')) else part
                    for part in text.split(","))  # fmt: skip


def _is_formula(text: str) -> bool:
    return text.startswith(FORMULA_STARTS) and _NUMBER.fullmatch(text) is None
