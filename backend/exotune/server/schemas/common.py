"""Shared field types: exoskeleton models, roles, pseudonymous codes."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

ExoModel = Literal["ewalk", "autonomyo", "other"]
Role = Literal["observer", "clinician", "admin"]

CODE_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
CODE_HINT = "1 to 64 letters, digits, '.', '_' or '-', starting with a letter or digit"

Code = Annotated[
    str,
    Field(pattern=CODE_PATTERN, description=f"Pseudonymous identifier: {CODE_HINT}."),
]


class InputModel(BaseModel):
    """A request body: unknown fields and NaN/inf are refused, and so are values of another
    JSON type than documented (``true`` or ``"1.5"`` for a number: strict, no coercion)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class OutputModel(BaseModel):
    """A response body, built from an ORM object."""

    model_config = ConfigDict(from_attributes=True)
