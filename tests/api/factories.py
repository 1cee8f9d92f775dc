"""Plain factory functions that write rows directly (no HTTP, no audit entries)."""

from __future__ import annotations

import itertools
from datetime import timedelta
from functools import cache

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from exotune.server.db.base import utcnow
from exotune.server.db.models import (
    AuthTokenRow,
    DeviceRow,
    SubjectRow,
    TrialRow,
    UserRow,
    VisitSessionRow,
)
from exotune.server.services.security import hash_password, new_token, token_digest

PASSWORD = "correct horse battery staple"
_serial = itertools.count(1)


@cache
def _password_hash(password: str) -> str:
    return hash_password(password)  # argon2 is slow on purpose: hash each password once


def make_user(
    session: Session,
    *,
    role: str = "observer",
    email: str | None = None,
    password: str = PASSWORD,
    active: bool = True,
) -> UserRow:
    """A user with a known password."""
    user = UserRow(
        email=(email or f"{role}-{next(_serial)}@clinic.example").lower(),
        role=role,
        password_hash=_password_hash(password),
        active=active,
    )
    session.add(user)
    session.flush()
    return user


def make_token(
    session: Session, user: UserRow, *, kind: str = "bearer", expires_in_s: float = 3600
) -> str:
    """A live bearer token (or cookie session) of ``user``; returns the raw token."""
    token = new_token()
    now = utcnow()
    session.add(
        AuthTokenRow(
            user_id=user.id,
            token_hash=token_digest(token),
            kind=kind,
            csrf_token_hash=token_digest("csrf-" + token) if kind == "cookie" else None,
            created_at=now,
            expires_at=now + timedelta(seconds=expires_in_s),
        )
    )
    session.flush()
    return token


def make_subject(
    session: Session, *, code: str | None = None, exo_model: str = "ewalk"
) -> SubjectRow:
    """A subject with a unique code."""
    subject = SubjectRow(code=code or f"S-{next(_serial):04d}", exo_model=exo_model)
    session.add(subject)
    session.flush()
    return subject


def make_device(
    session: Session, *, serial: str | None = None, exo_model: str = "ewalk"
) -> tuple[DeviceRow, str]:
    """A device and its raw token."""
    token = new_token()
    device = DeviceRow(
        serial=serial or f"EW-{next(_serial):04d}",
        exo_model=exo_model,
        token_hash=token_digest(token),
    )
    session.add(device)
    session.flush()
    return device, token


def make_recording_trial(session: Session, *, device: DeviceRow, user: UserRow) -> TrialRow:
    """Trial 1, recording, of a new subject's session on ``device`` opened by ``user``."""
    visit = VisitSessionRow(
        subject_id=make_subject(session).id, device_id=device.id, created_by=user.id
    )
    session.add(visit)
    session.flush()
    trial = TrialRow(session_id=visit.id, number=1, status="recording")
    session.add(trial)
    session.flush()
    return trial


def count_rows(session: Session, *models: type) -> dict[str, int]:
    """Row counts of some tables, to prove a failed request wrote nothing."""
    return {
        m.__tablename__: session.scalar(select(func.count()).select_from(m)) or 0 for m in models
    }
