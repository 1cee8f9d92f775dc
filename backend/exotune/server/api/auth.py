"""``/auth``: bearer tokens for scripts, cookie sessions (with CSRF) for browsers."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response, status
from fastapi.security import OAuth2PasswordRequestForm

from ..db.models import UserRow
from ..deps import (
    CSRF_COOKIE,
    SESSION_COOKIE,
    CurrentUser,
    PasswordDueAuth,
    SessionDep,
    SettingsDep,
    client_address,
)
from ..schemas.users import (
    LoginIn,
    LoginOut,
    MeOut,
    MeUpdate,
    PasswordChange,
    TokenOut,
    UserOut,
)
from ..services import auth, password_changes, users
from ..services.audit import actor_of
from ..settings import Settings
from . import API_PREFIX, documented
from .users import user_out

router = APIRouter(prefix="/auth", tags=["auth"])

_LOGIN_ERRORS = documented(
    status_401="Incorrect email or password (the same message for both).",
    status_429="Too many failed logins; the Retry-After header says when to retry.",
)


def _secure(request: Request, settings: Settings) -> bool:
    return (
        request.url.scheme == "https" if settings.cookie_secure is None else settings.cookie_secure
    )


@router.post("/token", responses=_LOGIN_ERRORS)
def issue_token(
    form: Annotated[OAuth2PasswordRequestForm, Depends()],
    request: Request,
    session: SessionDep,
    settings: SettingsDep,
) -> TokenOut:
    """Exchange an email (as ``username``) and password for a bearer token."""
    result = auth.login(
        session,
        email=form.username,
        password=form.password,
        client=client_address(request),
        kind="bearer",
        settings=settings,
    )
    return TokenOut(
        access_token=result.token,
        expires_in=settings.token_ttl_s,
        must_change_password=user_out(result.user, settings).must_change_password,
    )


@router.post("/login", responses=_LOGIN_ERRORS)
def login(
    body: LoginIn, request: Request, response: Response, session: SessionDep, settings: SettingsDep
) -> LoginOut:
    """Start a browser session: set the HttpOnly session cookie, return the CSRF token."""
    result = auth.login(
        session,
        email=body.email,
        password=body.password,
        client=client_address(request),
        kind="cookie",
        settings=settings,
    )
    assert result.csrf_token is not None
    secure = _secure(request, settings)
    response.set_cookie(
        SESSION_COOKIE,
        result.token,
        max_age=settings.session_ttl_s,
        path=API_PREFIX,
        secure=secure,
        httponly=True,
        samesite="strict",
    )
    # Readable by the page's script (double submit), so the page survives a reload;
    # the server checks the header against the hash stored with the session.
    response.set_cookie(
        CSRF_COOKIE,
        result.csrf_token,
        max_age=settings.session_ttl_s,
        path="/",
        secure=secure,
        httponly=False,
        samesite="strict",
    )
    return LoginOut(
        user=user_out(result.user, settings),
        csrf_token=result.csrf_token,
        expires_at=result.expires_at,
    )


@router.post("/logout", status_code=status.HTTP_204_NO_CONTENT)
def logout(current: PasswordDueAuth, session: SessionDep) -> Response:
    """End this session or revoke this bearer token."""
    auth.logout(session, auth_token=current.token, user=current.user)
    response = Response(status_code=status.HTTP_204_NO_CONTENT)
    response.delete_cookie(SESSION_COOKIE, path=API_PREFIX)
    response.delete_cookie(CSRF_COOKIE, path="/")
    return response


def _me(user: UserRow, settings: Settings) -> MeOut:
    return MeOut(
        **user_out(user, settings).model_dump(), exploration_trials=settings.exploration_trials
    )


@router.get("/me")
def me(current: PasswordDueAuth, settings: SettingsDep) -> MeOut:
    """Show the logged-in user (also one who must change their password first)."""
    return _me(current.user, settings)


@router.patch("/me", responses=documented(status_422="reaction_latency_s is not within 0–2 s."))
def update_me(
    body: MeUpdate, session: SessionDep, settings: SettingsDep, user: CurrentUser
) -> MeOut:
    """Change one's own reaction latency (any role)."""
    changed = users.update_me(session, user=user, changes=body, actor=actor_of(user=user))
    return _me(changed, settings)


@router.post(
    "/password",
    responses=documented(
        status_403="The current password is not correct (counted as a failed login).",
        status_422="The new password is the current one, too short, names the account or is "
        "guessable.",
        status_429="Too many wrong passwords: this session is ended, logins are blocked for "
        "Retry-After seconds.",
    ),
)
def change_password(
    body: PasswordChange,
    request: Request,
    current: PasswordDueAuth,
    session: SessionDep,
    settings: SettingsDep,
) -> UserOut:
    """Change one's own password (the current one too); every other session of the user ends."""
    user = password_changes.change_password(
        session,
        user=current.user,
        auth_token=current.token,
        current_password=body.current_password,
        new_password=body.new_password,
        client=client_address(request),
        settings=settings,
    )
    return user_out(user, settings)
