"""``/users`` (admin): list, create and change accounts, reset a password; responses never
include password hashes."""

from __future__ import annotations

from fastapi import APIRouter, status

from ..db.base import utcnow
from ..db.models import UserRow
from ..deps import RequireAdmin, SessionDep, SettingsDep
from ..schemas.users import PasswordReset, UserCreate, UserOut, UserUpdate
from ..services import password_changes, passwords, users
from ..services.audit import actor_of
from ..settings import Settings
from . import MAX_PAGE, PageLimit, PageOffset, documented

router = APIRouter(prefix="/users", tags=["users"])

_PASSWORD_REFUSED = "The password is too short, names the account or is guessable."


def user_out(user: UserRow, settings: Settings) -> UserOut:
    """An account as the API shows it; ``must_change_password`` also when it has expired."""
    due = passwords.change_due(user, max_age_days=settings.password_max_age_days, now=utcnow())
    return UserOut.model_validate(user).model_copy(update={"must_change_password": due is not None})


@router.get("")
def list_users(
    session: SessionDep,
    settings: SettingsDep,
    _admin: RequireAdmin,
    limit: PageLimit = MAX_PAGE,
    offset: PageOffset = 0,
) -> list[UserOut]:
    """List the accounts, oldest first (``limit``, ``offset`` page)."""
    found = users.list_users(session, limit=limit, offset=offset)
    return [user_out(u, settings) for u in found]


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses=documented(status_409="Email taken.", status_422=_PASSWORD_REFUSED),
)
def create_user(
    body: UserCreate, session: SessionDep, settings: SettingsDep, admin: RequireAdmin
) -> UserOut:
    """Create an account (a password of at least 10 characters that is not guessable)."""
    user = users.create_user(
        session,
        email=body.email,
        role=body.role,
        password=body.password,
        actor=actor_of(user=admin),
    )
    return user_out(user, settings)


@router.get("/{user_id}", responses=documented(status_404="No such user."))
def get_user(
    user_id: int, session: SessionDep, settings: SettingsDep, _admin: RequireAdmin
) -> UserOut:
    """Show one account."""
    return user_out(users.get_user(session, user_id=user_id), settings)


@router.patch(
    "/{user_id}",
    responses=documented(status_404="No such user.", status_409="It would leave no active admin."),
)
def update_user(
    user_id: int,
    body: UserUpdate,
    session: SessionDep,
    settings: SettingsDep,
    admin: RequireAdmin,
) -> UserOut:
    """Change the role and/or active flag of an account; deactivating ends its sessions."""
    user = users.update_user(session, user_id=user_id, changes=body, actor=actor_of(user=admin))
    return user_out(user, settings)


@router.post(
    "/{user_id}/password",
    responses=documented(
        status_403="Your own password: change it with POST /auth/password.",
        status_404="No such user.",
        status_422=_PASSWORD_REFUSED,
    ),
)
def reset_password(
    user_id: int,
    body: PasswordReset,
    session: SessionDep,
    settings: SettingsDep,
    admin: RequireAdmin,
) -> UserOut:
    """Set a temporary password; the account's sessions end and it must change it at login."""
    user, _ended = password_changes.reset_password(
        session, user_id=user_id, password=body.password, actor=actor_of(user=admin), by=admin
    )
    return user_out(user, settings)
