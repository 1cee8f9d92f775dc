"""User accounts: create, list, change role and active flag; passwords kept as argon2 hashes.

What a password must be is services/passwords.py; changing and resetting one is
services/password_changes.py.
"""

from __future__ import annotations

import re
from typing import Any

from sqlalchemy import and_, or_, select, update
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from ..db.base import utcnow
from ..db.models import ROLES, AuthTokenRow, UserRow
from ..errors import ConflictError, InvalidInputError, NotFoundError
from ..schemas.users import MeUpdate, UserUpdate
from . import audit
from .common import get_or_404
from .passwords import check_new_password
from .security import hash_password

# RFC 5322 dot-atom local part (no quoted forms) at a domain of letter/digit/hyphen labels:
# nothing a page could take for markup (``<img/src=x/onerror=…>@x.y`` was accepted before).
_ATOM = r"[a-z0-9!#$%&'*+/=?^_`{|}~-]+"
_LABEL = r"[a-z0-9](?:[a-z0-9-]{0,61}[a-z0-9])?"
_EMAIL = re.compile(rf"^{_ATOM}(?:\.{_ATOM})*@{_LABEL}(?:\.{_LABEL})+$")


def normalize_email(email: str) -> str:
    """The stored form of an email address (trimmed, lower case), or InvalidInputError."""
    value = email.strip().lower()
    if not _EMAIL.match(value) or len(value) > 320:
        raise InvalidInputError(f"{email!r} is not an email address.")
    return value


def snapshot(user: UserRow) -> dict[str, Any]:
    """What the audit log records of a user (never the password hash)."""
    return {"email": user.email, "role": user.role, "active": user.active}


def get_by_email(session: Session, email: str) -> UserRow | None:
    """The user with this (normalized) email, if any."""
    return session.scalar(select(UserRow).where(UserRow.email == email))


def create_user(session: Session, *, email: str, role: str, password: str, actor: str) -> UserRow:
    """Create an account with a hashed password."""
    address = normalize_email(email)
    if role not in ROLES:
        raise InvalidInputError(f"The role must be one of {', '.join(ROLES)}, not {role!r}.")
    check_new_password(password, email=address)
    if get_by_email(session, address) is not None:
        raise ConflictError(f"A user with the email {address} already exists.")
    user = UserRow(email=address, role=role, password_hash=hash_password(password), active=True)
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


def list_users(session: Session, *, limit: int | None = None, offset: int = 0) -> list[UserRow]:
    """List the accounts, oldest first (a page of them with ``limit``)."""
    return list(session.scalars(select(UserRow).order_by(UserRow.id).limit(limit).offset(offset)))


def get_user(session: Session, *, user_id: int) -> UserRow:
    """The user with this id, or 404."""
    return get_or_404(session, UserRow, user_id, "user")


def _lock_with_admins(session: Session, user_id: int) -> tuple[UserRow | None, list[UserRow]]:
    """The user with this id, and every active admin, their rows locked until commit."""
    # One statement in id order, so two admins demoting each other at once queue up
    # instead of deadlocking; the second then re-reads the first's row and finds
    # itself the last admin (PostgreSQL). SQLite has one writer at a time.
    rows = session.scalars(
        select(UserRow)
        .where(or_(UserRow.id == user_id, and_(UserRow.role == "admin", UserRow.active.is_(True))))
        .order_by(UserRow.id)
        .with_for_update()
        .execution_options(populate_existing=True)
    ).all()
    user = next((row for row in rows if row.id == user_id), None)
    return user, [row for row in rows if row.role == "admin" and row.active]


def revoke_tokens(session: Session, *, user_id: int, keep: int | None = None) -> int:
    """End every live session and bearer token of a user (but the one with id ``keep``).

    Returns how many were live.
    """
    statement = update(AuthTokenRow).where(
        AuthTokenRow.user_id == user_id, AuthTokenRow.revoked_at.is_(None)
    )
    if keep is not None:
        statement = statement.where(AuthTokenRow.id != keep)
    result = session.execute(
        statement.values(revoked_at=utcnow()).execution_options(synchronize_session=False)
    )
    return int(result.rowcount)  # type: ignore[attr-defined]


def update_user(session: Session, *, user_id: int, changes: UserUpdate, actor: str) -> UserRow:
    """Change a user's role and/or active flag; deactivating revokes their tokens.

    Refused (409) when it would leave no active admin.
    """
    user, admins = _lock_with_admins(session, user_id)
    if user is None:
        raise NotFoundError(f"There is no user with id {user_id}.")
    before = snapshot(user)
    values = changes.model_dump(exclude_unset=True)
    role, active = values.get("role", user.role), values.get("active", user.active)
    if user in admins and not (role == "admin" and active):
        if admins == [user]:
            change = "deactivated" if not active else f"made {role}"
            raise ConflictError(
                f"{user.email} is the last active admin and cannot be {change}; "
                "make another user an admin first."
            )
    user.role, user.active = role, active
    after = snapshot(user)
    if after == before:
        return user
    if not user.active:
        revoke_tokens(session, user_id=user.id)
    audit.record(
        session,
        actor=actor,
        action="user.updated",
        entity_type="user",
        entity_id=user.id,
        before=before,
        after=after,
    )
    return user


def update_me(session: Session, *, user: UserRow, changes: MeUpdate, actor: str) -> UserRow:
    """Change the logged-in user's own settings (the reaction latency); audit the change."""
    before = {"reaction_latency_s": user.reaction_latency_s}
    after = {"reaction_latency_s": changes.reaction_latency_s}
    if after == before:
        return user
    user.reaction_latency_s = changes.reaction_latency_s
    audit.record(
        session,
        actor=actor,
        action="user.settings_updated",
        entity_type="user",
        entity_id=user.id,
        before=before,
        after=after,
    )
    return user
