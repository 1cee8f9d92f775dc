"""``/auth``: bearer tokens for scripts, cookie sessions (with CSRF) for browsers."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Request, Response, status
from fastapi.security import OAuth2PasswordRequestForm

from ..deps import (
    CSRF_COOKIE,
    SESSION_COOKIE,
    CurrentAuth,
    CurrentUser,
    SessionDep,
    SettingsDep,
    client_address,
)
from ..schemas.users import LoginIn, LoginOut, MeUpdate, TokenOut, UserOut
from ..services import auth, users
from ..services.audit import actor_of
from ..settings import Settings
from . import API_PREFIX, documented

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
    return TokenOut(access_token=result.token, expires_in=settings.token_ttl_s)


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
        user=UserOut.model_validate(result.user),
        csrf_token=result.csrf_token,
        expires_at=result.expires_at,
    )


@router.post("/logout", status_code=status.HTTP_204_NO_CONTENT)
def logout(current: CurrentAuth, session: SessionDep) -> Response:
    """End this session or revoke this bearer token."""
    auth.logout(session, auth_token=current.token, user=current.user)
    response = Response(status_code=status.HTTP_204_NO_CONTENT)
    response.delete_cookie(SESSION_COOKIE, path=API_PREFIX)
    response.delete_cookie(CSRF_COOKIE, path="/")
    return response


@router.get("/me")
def me(user: CurrentUser) -> UserOut:
    """Show the logged-in user."""
    return UserOut.model_validate(user)


@router.patch("/me", responses=documented(status_422="reaction_latency_s is not within 0–2 s."))
def update_me(body: MeUpdate, session: SessionDep, user: CurrentUser) -> UserOut:
    """Change one's own reaction latency (any role)."""
    changed = users.update_me(session, user=user, changes=body, actor=actor_of(user=user))
    return UserOut.model_validate(changed)
