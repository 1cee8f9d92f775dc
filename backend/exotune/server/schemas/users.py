"""Users and the login bodies; no schema here ever carries a password hash."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import Field

from .common import InputModel, OutputModel, Role


class UserCreate(InputModel):
    """A new account."""

    email: str = Field(max_length=320, examples=["ana@clinic.example"])
    role: Role
    password: str = Field(max_length=1024, description="At least 10 characters.")


class UserOut(OutputModel):
    """An account as the API shows it."""

    id: int
    email: str
    role: Role
    active: bool
    created_at: datetime


class LoginIn(InputModel):
    """Browser login."""

    email: str = Field(max_length=320)
    password: str = Field(max_length=1024)


class LoginOut(OutputModel):
    """A started browser session: send ``csrf_token`` as ``X-CSRF-Token`` on writes."""

    user: UserOut
    csrf_token: str
    expires_at: datetime


class TokenOut(OutputModel):
    """An OAuth2 bearer token for scripts."""

    access_token: str
    token_type: Literal["bearer"] = "bearer"
    expires_in: int = Field(description="Seconds until the token expires.")
