"""Shared field types: exoskeleton models, roles, pseudonymous codes, free text."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

ExoModel = Literal["ewalk", "autonomyo", "other"]
Role = Literal["observer", "clinician", "admin"]

CODE_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
CODE_HINT = "1 to 64 letters, digits, '.', '_' or '-', starting with a letter or digit"

Code = Annotated[
    str,
    Field(pattern=CODE_PATTERN, description=f"Pseudonymous identifier: {CODE_HINT}."),
]

#: Characters free text never holds: C0/C1 controls but tab, line feed and carriage return
#: (a BEL, a NUL that SQLite stores and PostgreSQL refuses), and the Unicode bidirectional
#: overrides and isolates, which make a text display as something else than it says.
_FORBIDDEN_TEXT = frozenset(
    [chr(c) for c in range(0x20) if chr(c) not in "\t\n\r"]
    + [chr(c) for c in range(0x7F, 0xA0)]
    + [chr(c) for c in (*range(0x202A, 0x202F), *range(0x2066, 0x206A))]
)


def plain_text(value: str) -> str:
    """``value`` unless it holds a control or bidirectional-override character (ValueError)."""
    for position, char in enumerate(value):
        if char in _FORBIDDEN_TEXT:
            raise ValueError(
                f"holds the invisible control character U+{ord(char):04X} at position "
                f"{position}; remove it (tabs and line breaks are fine)"
            )
    return value


#: Free text (notes, reasons, meanings): no control or bidi-override characters.
Text = Annotated[str, AfterValidator(plain_text)]


class InputModel(BaseModel):
    """A request body: unknown fields and NaN/inf are refused, and so are values of another
    JSON type than documented (``true`` or ``"1.5"`` for a number: strict, no coercion)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class OutputModel(BaseModel):
    """A response body, built from an ORM object."""

    model_config = ConfigDict(from_attributes=True)
