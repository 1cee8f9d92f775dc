"""The world the authorization matrix runs in, its callers and the documented access rules.

Rules (docs/api.md, "Conventions of /api/v1"): roles are ordered observer < clinician <
admin; a device token is refused (401) by every user endpoint and a user token by every
device endpoint; a cookie-authenticated write without the session's own ``X-CSRF-Token`` is
403; an unknown, expired, logged-out, rotated or deactivated credential is 401.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import timedelta
from enum import Enum

from sqlalchemy.orm import Session

from api.factories import PASSWORD, make_device, make_subject, make_token, make_user
from api.helpers import bearer
from api.trialdata import trial_csv
from exotune.server.db.base import utcnow
from exotune.server.db.models import (
    AuthTokenRow,
    DeviceRow,
    LabelRow,
    TuningJobRow,
    UserRow,
    VisitSessionRow,
)
from exotune.server.deps import CSRF_HEADER, SESSION_COOKIE
from exotune.server.services.security import new_token, token_digest
from exotune.server.services.sessions import new_trial
from exotune.server.services.trial_import import import_trial

WORLD_SUBJECT = "S-REL-01"
LOGIN_EMAIL = "rel-login@clinic.example"


class Rule(Enum):
    """Who may call an endpoint (docs/api.md says it for each one)."""

    PUBLIC = "anyone"
    ANY_USER = "any logged-in user"
    CLINICIAN = "clinician or admin"
    ADMIN = "admin"
    OWN_DEVICE = "the device of the trial's session"
    ANY_DEVICE = "any device, for its own twin"


# Who calls: the roles, two devices, and the ways a credential can be wrong.
VALID_USERS = {"observer": "observer", "clinician": "clinician", "admin": "admin"}
COOKIE_CALLERS = ("cookie", "cookie_no_csrf", "cookie_other_csrf")  # clinician sessions
DEAD_CREDENTIALS = (
    "anonymous",
    "expired_bearer",
    "expired_cookie",
    "logged_out_bearer",
    "logged_out_cookie",
    "deactivated",
    "cookie_as_bearer",
    "bearer_as_cookie",
    "rotated_device",
    "unknown_token",
)
CALLERS = (*VALID_USERS, "device_a", "device_b", *COOKIE_CALLERS, *DEAD_CREDENTIALS)
UNSAFE = frozenset({"POST", "PUT", "PATCH", "DELETE"})
_ROLE_RANK = {"observer": 0, "clinician": 1, "admin": 2}
_MINIMUM = {Rule.ANY_USER: "observer", Rule.CLINICIAN: "clinician", Rule.ADMIN: "admin"}


def expected_status(rule: Rule, ok: int, method: str, caller: str) -> int:
    """The status a caller must get from an endpoint whose success status is ``ok``."""
    if rule is Rule.PUBLIC:
        return ok
    if caller in DEAD_CREDENTIALS:
        return 401
    is_device = caller in ("device_a", "device_b")
    if rule in (Rule.OWN_DEVICE, Rule.ANY_DEVICE):
        if not is_device:
            return 401
        return 403 if rule is Rule.OWN_DEVICE and caller == "device_b" else ok
    if is_device:
        return 401
    if caller in COOKIE_CALLERS:
        if caller != "cookie" and method in UNSAFE:
            return 403
        role = "clinician"
    else:
        role = VALID_USERS[caller]
    return ok if _ROLE_RANK[role] >= _ROLE_RANK[_MINIMUM[rule]] else 403


@dataclass
class World:
    """The objects every cell can use; cells that change state get fresh ones of their own."""

    subject_id: int
    session_id: int  # of device A, with an imported labelled trial
    trial_id: int  # the imported trial
    recording_trial_id: int  # device A streams into it
    device_a_id: int
    device_a_token: str
    label_id: int
    done_job_id: int


def build_world(s: Session) -> World:
    """A subject with a session on device A: an imported labelled trial and a recording one."""
    make_user(s, email=LOGIN_EMAIL)
    owner = make_user(s, role="clinician")
    subject = make_subject(s, code=WORLD_SUBJECT)
    device, token = make_device(s)
    visit = VisitSessionRow(subject_id=subject.id, device_id=device.id, created_by=owner.id)
    s.add(visit)
    s.flush()
    trial = import_trial(
        s,
        session_id=visit.id,
        data=trial_csv(WORLD_SUBJECT).encode(),
        filename="rel.csv",
        user_id=owner.id,
        actor="system",
    )
    recording = new_trial(s, visit=visit, status="recording")
    label = s.query(LabelRow).filter_by(trial_id=trial.id).order_by(LabelRow.t_s).first()
    assert label is not None
    done = TuningJobRow(subject_id=subject.id, method="bo", pair="W-S", status="succeeded")
    s.add(done)
    s.flush()
    return World(
        subject_id=subject.id,
        session_id=visit.id,
        trial_id=trial.id,
        recording_trial_id=recording.id,
        device_a_id=device.id,
        device_a_token=token,
        label_id=label.id,
        done_job_id=done.id,
    )


def _cookie(token: str, csrf: str | None) -> dict[str, str]:
    headers = {"Cookie": f"{SESSION_COOKIE}={token}"}
    if csrf is not None:
        headers[CSRF_HEADER] = csrf
    return headers


def _expire(s: Session, token: str) -> None:
    row = s.query(AuthTokenRow).filter_by(token_hash=token_digest(token)).one()
    row.expires_at = utcnow() - timedelta(seconds=1)  # moved, not waited for


def _revoke(s: Session, token: str) -> None:
    s.query(AuthTokenRow).filter_by(token_hash=token_digest(token)).one().revoked_at = utcnow()


def _rotated(s: Session) -> str:
    device, old = make_device(s)
    device.token_hash = token_digest(new_token())  # what rotate-token does to the old token
    return old


def credentials(s: Session, world: World, caller: str) -> dict[str, str]:
    """Fresh headers for one request of ``caller`` (a logout or rotation spoils no other cell)."""
    if caller in VALID_USERS:
        return bearer(make_token(s, make_user(s, role=VALID_USERS[caller])))
    if caller == "device_a":
        return bearer(world.device_a_token)
    if caller == "device_b":
        return bearer(make_device(s)[1])
    clinician: UserRow = make_user(s, role="clinician")
    if caller in COOKIE_CALLERS:
        token = make_token(s, clinician, kind="cookie")
        csrf = {
            "cookie": "csrf-" + token,  # the factory's CSRF token of this session
            "cookie_no_csrf": None,
            "cookie_other_csrf": "csrf-" + make_token(s, clinician, kind="cookie"),
        }[caller]
        return _cookie(token, csrf)
    if caller == "anonymous":
        return {}
    if caller in ("expired_bearer", "logged_out_bearer", "cookie_as_bearer"):
        kind = "cookie" if caller == "cookie_as_bearer" else "bearer"
        token = make_token(s, clinician, kind=kind)
        if caller == "expired_bearer":
            _expire(s, token)
        elif caller == "logged_out_bearer":
            _revoke(s, token)
        return bearer(token)
    if caller in ("expired_cookie", "logged_out_cookie", "bearer_as_cookie"):
        kind = "bearer" if caller == "bearer_as_cookie" else "cookie"
        token = make_token(s, clinician, kind=kind)
        if caller == "expired_cookie":
            _expire(s, token)
        elif caller == "logged_out_cookie":
            _revoke(s, token)
        return _cookie(token, "csrf-" + token)
    if caller == "deactivated":
        token = make_token(s, clinician)
        clinician.active = False
        return bearer(token)
    if caller == "rotated_device":
        return bearer(_rotated(s))
    assert caller == "unknown_token", caller
    return bearer(new_token())


def fresh_device(s: Session) -> DeviceRow:
    """A device of no session."""
    return make_device(s)[0]


__all__ = ["PASSWORD"]
