"""Annotated dependencies: SessionDep, CurrentUser, RequireClinician, RequireAdmin, DeviceAuth.

Also DeviceToken (a device's unchecked bearer token), SigningKeyDep and TwinHubDep. The
decisions (who may call) are authz.py's policies; this module hands them the request.

The session dependency is the one transaction boundary: it commits when the route
returns and rolls back when it raises (except an ``AppError`` with ``keep_writes``,
such as a failed login, whose record is the point). It has ``scope="function"``, so
the commit happens before the response is sent: a failed commit is an error response,
never a success the database does not hold.

The dependencies that only hand over what is on ``app.state`` are ``async``: FastAPI runs a
plain ``def`` dependency in a worker thread, and two such hops were a sixth of the cost of
a device's poll (docs/benchmarks.md, "Device twin").
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Iterator
from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import (
    APIKeyCookie,
    HTTPAuthorizationCredentials,
    HTTPBearer,
    OAuth2PasswordBearer,
)
from fastapi.security.utils import get_authorization_scheme_param
from sqlalchemy.orm import Session
from starlette.requests import HTTPConnection

from . import authz
from .admission import SESSION_COOKIE as SESSION_COOKIE
from .admission import Places
from .db.engine import run_after_commit
from .db.models import AuthTokenRow, DeviceRow, UserRow
from .errors import AppError
from .push.hub import TwinHub
from .services import auth
from .services.devices import authenticate_device
from .services.signing import SigningKey
from .settings import Settings

CSRF_COOKIE = "exotune_csrf"
CSRF_HEADER = "X-CSRF-Token"

_user_bearer = OAuth2PasswordBearer(
    tokenUrl="/api/v1/auth/token",
    auto_error=False,
    scheme_name="UserToken",
    description="A user's bearer token from POST /api/v1/auth/token.",
)
_session_cookie = APIKeyCookie(
    name=SESSION_COOKIE,
    auto_error=False,
    scheme_name="SessionCookie",
    description=f"Browser session from POST /api/v1/auth/login; writes also need {CSRF_HEADER}.",
)
DEVICE_SCHEME = "DeviceToken"  # the OpenAPI security scheme of the device's token
_device_bearer = HTTPBearer(
    auto_error=False,
    scheme_name=DEVICE_SCHEME,
    description="A device's bearer token from POST /api/v1/devices (admin).",
)


def app_settings(request: Request) -> Settings:
    """The app's settings."""
    settings: Settings = request.app.state.settings
    return settings


async def get_settings(request: Request) -> Settings:
    """The app's settings (a dependency: async, so FastAPI runs it without a thread)."""
    settings: Settings = request.app.state.settings
    return settings


async def admitted(request: Request) -> AsyncIterator[None]:
    """One of the process's places for requests with a database session (admission.py).

    Taken in the event loop once the body has arrived, before any thread or connection; given
    back when the endpoint returns (503 with Retry-After when none frees in time).
    """
    places: Places = request.app.state.places
    await places.acquire()
    try:
        yield
    finally:
        places.release()


def get_session(
    request: Request, _place: Annotated[None, Depends(admitted, scope="function")]
) -> Iterator[Session]:
    """One database session per request: commit on success, roll back on error.

    What a route gave :func:`~.db.engine.after_commit` runs after the commit, before the
    answer is sent.
    """
    session: Session = request.app.state.sessions()
    try:
        yield session
    except AppError as exc:
        if exc.keep_writes:
            session.commit()
            run_after_commit(session)
        else:
            session.rollback()
        raise
    except BaseException:
        session.rollback()
        raise
    else:
        session.commit()
        run_after_commit(session)
    finally:
        session.close()


SettingsDep = Annotated[Settings, Depends(get_settings)]
SessionDep = Annotated[Session, Depends(get_session, scope="function")]


@dataclass(frozen=True)
class Authenticated:
    """Who is calling, and with which session or token."""

    user: UserRow
    token: AuthTokenRow


def _authenticated(
    request: Request, session: Session, bearer: str | None, cookie: str | None
) -> Authenticated:
    """Authenticate a user by bearer token, else by session cookie (+ CSRF header on writes)."""
    authz.require_user_login(bearer=bearer, cookie=cookie)
    if bearer:
        token = auth.authenticate(session, token=bearer, kind="bearer")
    else:
        assert cookie  # require_user_login
        token = auth.authenticate(session, token=cookie, kind="cookie")
        csrf_header = request.headers.get(CSRF_HEADER)
        authz.require_csrf(token, method=request.method, csrf_header=csrf_header)
    return Authenticated(token.user, token)


def get_auth(
    request: Request,
    session: SessionDep,
    bearer: Annotated[str | None, Depends(_user_bearer)],
    cookie: Annotated[str | None, Depends(_session_cookie)],
) -> Authenticated:
    """The logged-in user, whose password need not be changed first (else 403)."""
    current = _authenticated(request, session, bearer, cookie)
    max_age_days = app_settings(request).password_max_age_days
    authz.require_password_current(current.user, max_age_days=max_age_days)
    return current


def get_auth_password_due(
    request: Request,
    session: SessionDep,
    bearer: Annotated[str | None, Depends(_user_bearer)],
    cookie: Annotated[str | None, Depends(_session_cookie)],
) -> Authenticated:
    """The logged-in user, also one who must change their password first (/auth/me, …)."""
    return _authenticated(request, session, bearer, cookie)


CurrentAuth = Annotated[Authenticated, Depends(get_auth)]
#: The caller of the endpoints open to a user whose password must be changed first:
#: ``/auth/me``, ``/auth/logout`` and ``/auth/password`` (authz.require_password_current).
PasswordDueAuth = Annotated[Authenticated, Depends(get_auth_password_due)]


def get_current_user(current: CurrentAuth) -> UserRow:
    """The logged-in user (any role)."""
    return current.user


CurrentUser = Annotated[UserRow, Depends(get_current_user)]


def require_clinician(user: CurrentUser) -> UserRow:
    """The logged-in user, who must be a clinician or an admin."""
    authz.require_role(user, "clinician")
    return user


def require_admin(user: CurrentUser) -> UserRow:
    """The logged-in user, who must be an admin."""
    authz.require_role(user, "admin")
    return user


def require_clinician_auth(current: CurrentAuth) -> Authenticated:
    """The logged-in clinician or admin with the session or token they came with."""
    authz.require_role(current.user, "clinician")
    return current


RequireClinician = Annotated[UserRow, Depends(require_clinician)]
#: A clinician's request whose session a security refusal may end (a signature).
RequireClinicianAuth = Annotated[Authenticated, Depends(require_clinician_auth)]
RequireAdmin = Annotated[UserRow, Depends(require_admin)]


#: The device bearer credentials as sent (None without them), for a route that refuses
#: their absence itself, after its path is validated (the chunk upload).
DeviceCredentials = Annotated[HTTPAuthorizationCredentials | None, Depends(_device_bearer)]


def device_token_of(request: HTTPConnection) -> str:
    """The device bearer token of a request, read as ``HTTPBearer`` reads it; else 401.

    For the device's poll (api/twin.py), which reads it without a dependency: resolving
    dependencies was a third of the cost of answering an unchanged twin from memory.
    """
    scheme, credentials = get_authorization_scheme_param(request.headers.get("Authorization"))
    if not (scheme and credentials) or scheme.lower() != "bearer":
        return authz.require_device_token(None)
    return credentials


async def get_device_token(credentials: DeviceCredentials) -> str:
    """The device bearer token of the request, not yet checked against the database.

    For routes that check it in their own short transaction: a long-poll must not hold
    a database connection while it waits.
    """
    return authz.require_device_token(None if credentials is None else credentials.credentials)


DeviceToken = Annotated[str, Depends(get_device_token)]


def get_device(session: SessionDep, token: DeviceToken) -> DeviceRow:
    """The device whose bearer token came with the request (user tokens never match)."""
    return authenticate_device(session, token=token)


DeviceAuth = Annotated[DeviceRow, Depends(get_device)]


async def get_signing_key(request: Request) -> SigningKey:
    """The key that signs threshold documents (loaded at start-up)."""
    key: SigningKey = request.app.state.signing_key
    return key


async def get_twin_hub(request: Request) -> TwinHub:
    """The in-process notifier of device-twin changes."""
    hub: TwinHub = request.app.state.twin_hub
    return hub


SigningKeyDep = Annotated[SigningKey, Depends(get_signing_key)]
TwinHubDep = Annotated[TwinHub, Depends(get_twin_hub)]


def client_address(request: Request) -> str:
    """The client's IP address: the peer's, or the one a trusted proxy forwarded.

    Forwarded addresses are believed only from ``EXOTUNE_TRUSTED_PROXIES`` (the app's proxy
    headers middleware rewrites the peer address then); anyone else's X-Forwarded-For is ignored.
    """
    return request.client.host if request.client else "unknown"
