"""``/users`` (admin): list, create and change accounts; responses never include password hashes."""

from __future__ import annotations

from fastapi import APIRouter, status

from ..deps import RequireAdmin, SessionDep
from ..schemas.users import UserCreate, UserOut, UserUpdate
from ..services import users
from ..services.audit import actor_of
from . import MAX_PAGE, PageLimit, PageOffset, documented

router = APIRouter(prefix="/users", tags=["users"])


@router.get("")
def list_users(
    session: SessionDep, _admin: RequireAdmin, limit: PageLimit = MAX_PAGE, offset: PageOffset = 0
) -> list[UserOut]:
    """List the accounts, oldest first (``limit``, ``offset`` page)."""
    found = users.list_users(session, limit=limit, offset=offset)
    return [UserOut.model_validate(u) for u in found]


@router.post(
    "", status_code=status.HTTP_201_CREATED, responses=documented(status_409="Email taken.")
)
def create_user(body: UserCreate, session: SessionDep, admin: RequireAdmin) -> UserOut:
    """Create an account (password at least 10 characters)."""
    user = users.create_user(
        session,
        email=body.email,
        role=body.role,
        password=body.password,
        actor=actor_of(user=admin),
    )
    return UserOut.model_validate(user)


@router.get("/{user_id}", responses=documented(status_404="No such user."))
def get_user(user_id: int, session: SessionDep, _admin: RequireAdmin) -> UserOut:
    """Show one account."""
    return UserOut.model_validate(users.get_user(session, user_id=user_id))


@router.patch(
    "/{user_id}",
    responses=documented(status_404="No such user.", status_409="It would leave no active admin."),
)
def update_user(
    user_id: int, body: UserUpdate, session: SessionDep, admin: RequireAdmin
) -> UserOut:
    """Change the role and/or active flag of an account; deactivating ends its sessions."""
    user = users.update_user(session, user_id=user_id, changes=body, actor=actor_of(user=admin))
    return UserOut.model_validate(user)
