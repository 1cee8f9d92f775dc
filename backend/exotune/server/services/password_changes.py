"""Changing a password: by its user (with the current one) or by an administrator (a reset).

A user's change needs the current password, and a wrong one is a failed login of that user
(``auth.signature_failed``, as a wrong signature password is): it counts towards the same
limits (and the session's own: :mod:`.auth`), counted before the password is verified, and
the failure that reaches the limit ends the session and blocks the pair's logins for the
wait. The new password must follow the rules (services/passwords.py) and differ from the
current one; on success every *other* session and bearer token of the user
ends (someone who knew the old password is logged out), this one goes on; ``password_version``
goes up, so a token a racing login issued for the old password is refused too.

An administrator's reset sets a temporary password (the same rules) and ends every session
of the account; the account must change it at its next login (``must_change_password``).
Both are audited (``auth.password_changed``, ``user.password_reset``), never the password.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

from ..db.base import utcnow
from ..db.models import AuthTokenRow, UserRow
from ..errors import ForbiddenError, InvalidInputError
from ..settings import Settings
from . import audit, auth
from .passwords import change_due, check_new_password
from .security import hash_password, verify_password
from .users import get_user, revoke_tokens

WRONG_CURRENT = "The current password is not correct: enter the password you logged in with."


def _set(session: Session, user: UserRow, password: str, *, must_change: bool) -> None:
    """A new password, and a new ``password_version``: tokens issued for the old one end."""
    user.password_hash = hash_password(password)
    user.password_changed_at = utcnow()
    user.must_change_password = must_change
    # In SQL: two changes at once each add one (the second waits for the first's row lock).
    user.password_version = UserRow.password_version + 1
    session.flush()
    session.refresh(user, ["password_version"])


def _refused(session: Session, user: UserRow, **after: Any) -> None:
    """An attempt with a wrong current password, kept in the trail (the error keeps writes)."""
    audit.record(
        session,
        actor=user.email,
        action="auth.password_change_refused",
        entity_type="user",
        entity_id=user.id,
        after=after,
    )


def _check_current(
    session: Session,
    *,
    user: UserRow,
    auth_token: AuthTokenRow,
    password: str,
    client: str,
    settings: Settings,
) -> None:
    """The current password, counted as a login: 403 when wrong, 429 (session ended) at limit."""
    limits: dict[str, Any] = {"auth_token": auth_token, "client": client, "settings": settings}
    try:  # the failure slot first (blocked: the password is not even checked)
        slot = auth.reserve_signature(session, user=user, kind="password_change", **limits)
    except auth.SignatureRefusedError as exc:
        if exc.session_ended:  # once per session; a refusal leaving it open is only counted
            _refused(
                session, user, reason="too many wrong passwords", retry_after_s=exc.retry_after_s
            )
        raise
    if verify_password(user.password_hash, password):
        auth.signature_right(session, slot)
        return
    try:
        failures = auth.signature_failed(session, slot=slot, user=user, **limits)
    except auth.SignatureRefusedError as exc:
        _refused(
            session,
            user,
            reason="wrong current password",
            client=client,
            session_ended=exc.session_ended,
        )
        raise
    _refused(session, user, reason="wrong current password", client=client, failures=failures)
    raise ForbiddenError(WRONG_CURRENT, keep_writes=True)


def change_password(
    session: Session,
    *,
    user: UserRow,
    auth_token: AuthTokenRow,
    current_password: str,
    new_password: str,
    client: str,
    settings: Settings,
) -> UserRow:
    """Change one's own password; every other session and token of the user ends."""
    client = client[:64]
    _check_current(
        session,
        user=user,
        auth_token=auth_token,
        password=current_password,
        client=client,
        settings=settings,
    )
    if new_password == current_password:
        raise InvalidInputError(
            "The new password is the current one: choose a different, new passphrase."
        )
    check_new_password(new_password, email=user.email)
    due = change_due(user, max_age_days=settings.password_max_age_days, now=utcnow())
    _set(session, user, new_password, must_change=False)
    auth_token.password_version = user.password_version  # this session goes on
    ended = revoke_tokens(session, user_id=user.id, keep=auth_token.id)
    audit.record(
        session,
        actor=user.email,
        action="auth.password_changed",
        entity_type="user",
        entity_id=user.id,
        after={
            "client": client,
            "kind": auth_token.kind,
            "auth_token_id": auth_token.id,
            "other_sessions_ended": ended,
            "was_due": due,
        },
    )
    return user


def reset_password(
    session: Session, *, user_id: int, password: str, actor: str, by: UserRow | None = None
) -> tuple[UserRow, int]:
    """Set a temporary password that must be changed at the next login; end every session.

    ``by`` is the administrator doing it through the API (None: the command line), who may
    not reset their own password here. Returns the user and how many sessions ended.
    """
    user = get_user(session, user_id=user_id)
    if by is not None and by.id == user.id:
        raise ForbiddenError(
            "You cannot reset your own password: change it with POST /api/v1/auth/password "
            "(the dashboard's Change password page), which asks for your current one."
        )
    check_new_password(password, email=user.email)
    _set(session, user, password, must_change=True)
    ended = revoke_tokens(session, user_id=user.id)
    audit.record(
        session,
        actor=actor,
        action="user.password_reset",
        entity_type="user",
        entity_id=user.id,
        after={"email": user.email, "must_change_password": True, "sessions_ended": ended},
    )
    return user, ended
