"""User accounts: create and list; passwords are stored as argon2 hashes only."""

from __future__ import annotations

import re
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from ..db.models import ROLES, User
from ..errors import ConflictError, InvalidInputError
from . import audit
from .security import hash_password

MIN_PASSWORD_LENGTH = 10
MAX_PASSWORD_LENGTH = 1024
_EMAIL = re.compile(r"^[^@\s]+@[^@\s]+$")


def normalize_email(email: str) -> str:
    """The stored form of an email address (trimmed, lower case), or InvalidInputError."""
    value = email.strip().lower()
    if not _EMAIL.match(value) or len(value) > 320:
        raise InvalidInputError(f"{email!r} is not an email address.")
    return value


def check_password(password: str) -> None:
    """Refuse passwords that are too short or too long."""
    if len(password) < MIN_PASSWORD_LENGTH:
        raise InvalidInputError(
            f"The password must be at least {MIN_PASSWORD_LENGTH} characters long."
        )
    if len(password) > MAX_PASSWORD_LENGTH:
        raise InvalidInputError(f"The password must be at most {MAX_PASSWORD_LENGTH} characters.")


def snapshot(user: User) -> dict[str, Any]:
    """What the audit log records of a user (never the password hash)."""
    return {"email": user.email, "role": user.role, "active": user.active}


def get_by_email(session: Session, email: str) -> User | None:
    """The user with this (normalized) email, if any."""
    return session.scalar(select(User).where(User.email == email))


def create_user(session: Session, *, email: str, role: str, password: str, actor: str) -> User:
    """Create an account with a hashed password."""
    address = normalize_email(email)
    if role not in ROLES:
        raise InvalidInputError(f"The role must be one of {', '.join(ROLES)}, not {role!r}.")
    check_password(password)
    if get_by_email(session, address) is not None:
        raise ConflictError(f"A user with the email {address} already exists.")
    user = User(email=address, role=role, password_hash=hash_password(password), active=True)
    session.add(user)
    try:
        session.flush()
    except IntegrityError:  # a concurrent request created the same email first
        raise ConflictError(f"A user with the email {address} already exists.") from None
    audit.record(
        session,
        actor=actor,
        action="user.created",
        entity_type="user",
        entity_id=user.id,
        after=snapshot(user),
    )
    return user


def list_users(session: Session) -> list[User]:
    """List every account, oldest first."""
    return list(session.scalars(select(User).order_by(User.id)))
