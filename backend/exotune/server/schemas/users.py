"""Users and the login bodies; no schema here ever carries a password hash."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import Field, model_validator

from .common import InputModel, OutputModel, Role

PASSWORD_RULES = (
    "At least 10 characters, not guessable (no repeats, sequences, keyboard rows or common "
    "passwords, nothing of the email name); a passphrase of a few unrelated words is best."
)


class UserCreate(InputModel):
    """A new account."""

    email: str = Field(max_length=320, examples=["ana@clinic.example"])
    role: Role
    password: str = Field(max_length=1024, description=PASSWORD_RULES)


class UserUpdate(InputModel):
    """Changes to an account: its role and whether it is active (nothing else changes here)."""

    role: Role | None = None
    active: bool | None = Field(
        default=None, description="false: the user cannot log in; their sessions end at once."
    )

    @model_validator(mode="after")
    def _not_null(self) -> UserUpdate:
        for name in self.model_fields_set:
            if getattr(self, name) is None:
                raise ValueError(f"{name} cannot be null")
        return self


class UserOut(OutputModel):
    """An account as the API shows it."""

    id: int
    email: str
    role: Role
    active: bool
    created_at: datetime
    reaction_latency_s: float = Field(
        description="The user's reaction latency (s): the live page subtracts it from presses."
    )
    password_changed_at: datetime | None = Field(description="When the password was last set.")
    must_change_password: bool = Field(
        description="true: the password must be changed before anything else (an administrator "
        "reset it, or it is older than EXOTUNE_PASSWORD_MAX_AGE_DAYS); until then only "
        "POST /auth/password, GET /auth/me and POST /auth/logout are open."
    )


class MeOut(UserOut):
    """The logged-in user, with what the server lets the dashboard offer them."""

    exploration_trials: bool = Field(
        description="The server lets clinicians sign a proposed set for one trial only "
        "(EXOTUNE_EXPLORATION_TRIALS): the live page then offers it."
    )


class MeUpdate(InputModel):
    """Changes to one's own account: today only the reaction latency."""

    reaction_latency_s: float = Field(
        ge=0, le=2, description="Reaction latency in seconds (0–2).", examples=[0.3]
    )


class PasswordChange(InputModel):
    """One's own password change: the current password and the new one."""

    current_password: str = Field(max_length=1024)
    new_password: str = Field(max_length=1024, description=PASSWORD_RULES)


class PasswordReset(InputModel):
    """An administrator's reset: a temporary password the user must change at the next login."""

    password: str = Field(max_length=1024, description=PASSWORD_RULES)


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
    must_change_password: bool = Field(
        default=False,
        description="true: the token works only for POST /auth/password, GET /auth/me and "
        "POST /auth/logout until the password is changed.",
    )
