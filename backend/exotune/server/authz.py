"""Every authorization policy of the server, by name: the decision and the error of a refusal.

Authentication (which user or device is calling) is services/auth.py and
services/devices.py; this module decides what a caller may do. It imports no FastAPI,
so services call it too; deps.py wraps the request policies as ``Annotated`` dependencies.

========================  ==============================================  ==================
policy                    applied by                                      refusal
========================  ==============================================  ==================
require_user_login        deps.get_auth (every user endpoint)             401
require_csrf              deps.get_auth (cookie-authenticated writes)     403
require_password_current  deps.get_auth (every user endpoint but          403;
                          /auth/me, /auth/logout, /auth/password);        close 4403
                          api/live (the live socket)
require_role              deps.RequireClinician, deps.RequireAdmin        403
require_device_binding    services/sessions.create_session (a session     403
                          with a device: the device runs its subject's
                          thresholds)
require_device_token      deps.DeviceToken, api/ingest (chunk uploads)    401
require_own_trial         services/chunk_store (a device's chunks)        403
require_same_origin       api/live (the live socket)                      close 4403
require_socket_login      api/live (the live socket)                      close 4401
require_signature         services/approvals.approve (a failed login:     403, audited;
                          services/auth.signature_failed)                 429 at the limit
========================  ==============================================  ==================

A device's twin (``/device/state``) is the twin of the device its token names: no id
in the path, so nothing to decide. The matrix test (tests/reliability/test_authorization.py)
holds every route to these policies.
"""

from __future__ import annotations

from typing import TypeVar

from .db.base import utcnow
from .db.models import ROLES, AuthTokenRow, UserRow
from .errors import AuthenticationError, ForbiddenError
from .services.passwords import change_due
from .services.security import same_token, verify_password

ROLE_RANK = {role: rank for rank, role in enumerate(ROLES)}  # observer < clinician < admin
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
T = TypeVar("T")


def has_role(user: UserRow, minimum: str) -> bool:
    """True when the user's role is ``minimum`` or above it."""
    return ROLE_RANK[user.role] >= ROLE_RANK[minimum]


def require_role(user: UserRow, minimum: str) -> None:
    """Refuse users below ``minimum`` (observer < clinician < admin) with 403."""
    if not has_role(user, minimum):
        raise ForbiddenError(
            f"This needs the {minimum} role or higher; you are signed in as {user.role}."
        )


def require_device_binding(user: UserRow, *, device_serial: str) -> None:
    """Refuse a non-clinician binding a device to a subject (a session with a device, 403).

    The device runs the approved thresholds of its open session's subject (issue 17 #6), so
    choosing who wears it is a clinical decision, as approving a set is.
    """
    if not has_role(user, "clinician"):
        raise ForbiddenError(
            f"Only a clinician may open a session with device {device_serial}: the device will "
            f"run that subject's approved thresholds. You are signed in as {user.role}; ask a "
            "clinician, or open the session without a device."
        )


def require_user_login(*, bearer: str | None, cookie: str | None) -> None:
    """Refuse a user endpoint's request with neither a bearer token nor a session cookie (401)."""
    if not bearer and not cookie:
        raise AuthenticationError(
            "Log in first: send a bearer token (POST /api/v1/auth/token) "
            "or the session cookie (POST /api/v1/auth/login)."
        )


def require_csrf(auth_token: AuthTokenRow, *, method: str, csrf_header: str | None) -> None:
    """Refuse a cookie-authenticated write whose X-CSRF-Token header does not match (403)."""
    if method in SAFE_METHODS or auth_token.csrf_token_hash is None:
        return
    if not csrf_header or not same_token(csrf_header, auth_token.csrf_token_hash):
        raise ForbiddenError(
            "Missing or wrong X-CSRF-Token header: a browser session must send the "
            "csrf_token it got at login with every write."
        )


def require_password_current(user: UserRow, *, max_age_days: int) -> None:
    """Refuse (403) a user whose password must be changed first (reset by an admin, or too old).

    Such a user's session may only change the password, show who is logged in, and log out.
    """
    due = change_due(user, max_age_days=max_age_days, now=utcnow())
    if due is not None:
        raise ForbiddenError(
            f"{due}: change your password before you go on (the dashboard's Change password "
            "page, or POST /api/v1/auth/password with the current and a new password)."
        )


def require_device_token(token: str | None) -> str:
    """The bearer token of a device endpoint's request; 401 without one (checked later)."""
    if token is None:
        raise AuthenticationError(
            "This endpoint is for devices: send the device token as 'Authorization: Bearer …'."
        )
    return token


def require_own_trial(*, trial_id: int, owner_device_id: int | None, device_id: int) -> None:
    """Refuse a device writing to a trial of another device's (or no device's) session (403)."""
    if owner_device_id != device_id:
        raise ForbiddenError(
            f"Trial {trial_id} belongs to a session of another device; "
            "a device writes only to trials of its own sessions."
        )


def is_foreign_origin(origin: str | None, host: str) -> bool:
    """True when an Origin header names another site than the Host the request came to."""
    if origin is None:
        return False  # not a browser: nothing to hijack
    host = host.lower()
    return origin.lower() not in {f"http://{host}", f"https://{host}"}


def require_same_origin(origin: str | None, host: str) -> None:
    """Refuse a socket opened by a page of another site (cross-site WebSocket hijacking, 403)."""
    if is_foreign_origin(origin, host):
        raise ForbiddenError("This socket takes pages of this server only.")


def require_socket_login(credentials: T | None) -> T:
    """The credentials a live socket came with; 401 without a user's cookie or bearer token."""
    if credentials is None:
        raise AuthenticationError("Log in first: this socket needs the session cookie.")
    return credentials


def require_signature(user: UserRow, password: str) -> None:
    """Refuse a signature whose re-entered password is not the signer's (403, kept writes)."""
    if not verify_password(user.password_hash, password):
        raise ForbiddenError(
            "The password is not correct: a signature is given by re-entering your own password.",
            keep_writes=True,
        )
