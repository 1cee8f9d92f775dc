"""Devices: registered by an admin; authenticated by a bearer token stored as a digest only."""

from __future__ import annotations

from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from ..db.base import utcnow
from ..db.models import DeviceRow
from ..errors import AuthenticationError, ConflictError
from ..schemas.devices import DeviceCreate
from . import audit
from .common import get_or_404
from .security import new_token, token_digest


def snapshot(device: DeviceRow) -> dict[str, Any]:
    """What the audit log records of a device (never its token or digest)."""
    return {"serial": device.serial, "exo_model": device.exo_model}


def create_device(
    session: Session, *, device_in: DeviceCreate, actor: str
) -> tuple[DeviceRow, str]:
    """Register a device; return it with its token (the only time the token exists in clear)."""
    duplicate = ConflictError(f"A device with the serial {device_in.serial!r} already exists.")
    if session.scalar(select(DeviceRow.id).where(DeviceRow.serial == device_in.serial)) is not None:
        raise duplicate
    token = new_token()
    device = DeviceRow(
        serial=device_in.serial, exo_model=device_in.exo_model, token_hash=token_digest(token)
    )
    session.add(device)
    try:
        session.flush()
    except IntegrityError:
        raise duplicate from None
    audit.record(
        session,
        actor=actor,
        action="device.created",
        entity_type="device",
        entity_id=device.id,
        after=snapshot(device) | {"token_issued": True},
    )
    return device, token


def get_device(session: Session, *, device_id: int) -> DeviceRow:
    """The device with this id, or 404."""
    return get_or_404(session, DeviceRow, device_id, "device")


def list_devices(session: Session, *, limit: int | None = None, offset: int = 0) -> list[DeviceRow]:
    """List devices by serial."""
    return list(
        session.scalars(select(DeviceRow).order_by(DeviceRow.serial).limit(limit).offset(offset))
    )


def rotate_token(session: Session, *, device_id: int, actor: str) -> tuple[DeviceRow, str]:
    """Give a device a new token; the old one stops working at once."""
    device = get_device(session, device_id=device_id)
    token = new_token()
    device.token_hash = token_digest(token)
    device.token_rotated_at = utcnow()
    audit.record(
        session,
        actor=actor,
        action="device.token_rotated",
        entity_type="device",
        entity_id=device.id,
        after=snapshot(device) | {"token_rotated_at": audit.format_time(device.token_rotated_at)},
    )
    return device, token


def authenticate_device(session: Session, *, token: str) -> DeviceRow:
    """The device a bearer token belongs to, or 401 (a user's token never matches)."""
    device = session.scalar(select(DeviceRow).where(DeviceRow.token_hash == token_digest(token)))
    if device is None:
        raise AuthenticationError("This device token is not valid (it may have been rotated).")
    return device
