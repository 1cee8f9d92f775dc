"""What devices report of themselves, and the device list that compares it with desired.

``devices.reported`` holds ``{"report": <last report + received_at>, "last_rejection":
<the last rejection reported, kept when later reports carry none>}``.
"""

from __future__ import annotations

from collections.abc import Iterable
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import update
from sqlalchemy.orm import Session

from ...device import document as documents
from ..db.base import utcnow
from ..db.models import DeviceRow
from ..errors import NotFoundError
from . import audit, twin
from .devices import list_devices
from .signing import SigningKey

ONLINE_WINDOW = timedelta(seconds=90)
SEEN_RESOLUTION = timedelta(seconds=15)  # a poll refreshes last_seen_at at most this often


def last_reported_state(device: DeviceRow) -> dict[str, Any] | None:
    """The device's last report (with received_at), or None before the first."""
    report = (device.reported or {}).get("report")
    return dict(report) if report else None


def last_rejection(device: DeviceRow) -> dict[str, Any] | None:
    """The last threshold document the device reported rejecting, or None."""
    rejection = (device.reported or {}).get("last_rejection")
    return dict(rejection) if rejection else None


def mark_seen(device: DeviceRow, *, now: datetime | None = None) -> None:
    """Stamp ``last_seen_at`` (skipped when it is fresher than SEEN_RESOLUTION)."""
    now = now or utcnow()
    if device.last_seen_at is None or now - device.last_seen_at >= SEEN_RESOLUTION:
        device.last_seen_at = now


def stamp_seen(session: Session, device_ids: Iterable[int]) -> None:
    """Stamp ``last_seen_at`` of devices whose polls were answered from memory (twin cache)."""
    ids = sorted(set(device_ids))
    if ids:
        session.execute(
            update(DeviceRow).where(DeviceRow.id.in_(ids)).values(last_seen_at=utcnow())
        )


def record_reported_state(
    session: Session, *, device_id: int, report: dict[str, Any]
) -> dict[str, Any]:
    """Store a device's report; audit a change of the applied document and a new rejection."""
    # Locked (PostgreSQL): two reports at once must not both compare with the same old one.
    device = session.get(DeviceRow, device_id, with_for_update=True, populate_existing=True)
    if device is None:
        raise NotFoundError(f"There is no device with id {device_id}.")
    previous = last_reported_state(device) or {}
    rejection = last_rejection(device)
    now = utcnow()
    stored = report | {"received_at": audit.format_time(now)}
    new_rejection = report.get("rejected")
    device.reported = {
        "report": stored,
        "last_rejection": new_rejection or rejection,
    }
    device.last_seen_at = now
    actor = audit.actor_of(device=device)
    applied_keys = ("applied_version", "applied_document_hash", "applied_at")
    before = {key: previous.get(key) for key in applied_keys}
    after = {key: report.get(key) for key in applied_keys}
    if (before["applied_version"], before["applied_document_hash"]) != (
        after["applied_version"],
        after["applied_document_hash"],
    ):
        audit.record(
            session,
            actor=actor,
            action="device.applied",
            entity_type="device",
            entity_id=device.id,
            before=before,
            after=after,
        )
    _audit_exploration(session, actor, device, previous.get("exploration"), report)
    if new_rejection is not None and new_rejection != rejection:
        audit.record(
            session,
            actor=actor,
            action="device.document_rejected",
            entity_type="device",
            entity_id=device.id,
            after=new_rejection,
        )
    return stored


def _audit_exploration(
    session: Session,
    actor: str,
    device: DeviceRow,
    before: dict[str, Any] | None,
    report: dict[str, Any],
) -> None:
    """Audit a change of the device's single-trial document or of its status, once."""
    after = report.get("exploration")
    keys = ("trial_id", "document_hash", "status")
    if after is None or (before and all(before.get(k) == after.get(k) for k in keys)):
        return
    audit.record(
        session,
        actor=actor,
        action="device.exploration",
        entity_type="device",
        entity_id=device.id,
        before=None if before is None else {k: before.get(k) for k in keys},
        after=after,
    )


def device_list(
    session: Session, *, key: SigningKey, limit: int | None = None, offset: int = 0
) -> list[dict[str, Any]]:
    """Every device with its desired and applied versions, sync, online and trial."""
    now = utcnow()
    fields = "id serial exo_model created_at token_rotated_at last_seen_at".split()
    listed = []
    for device in list_devices(session, limit=limit, offset=offset):
        desired = twin.desired_state(session, device=device, key=key)
        report = last_reported_state(device) or {}
        seen = device.last_seen_at
        listed.append(
            {name: getattr(device, name) for name in fields}
            | {
                "desired_version": desired.version,
                "applied_version": report.get("applied_version"),
                "in_sync": report.get("applied_document_hash") == desired.document_hash,
                "online": seen is not None and now - seen <= ONLINE_WINDOW,
                "active_trial": desired.body["active_trial"],
                "last_rejection": last_rejection(device),
                "exploration_desired": _served_exploration(desired.body.get("exploration")),
                "exploration_reported": report.get("exploration"),
            }
        )
    return listed


def _served_exploration(single_trial: dict[str, Any] | None) -> dict[str, Any] | None:
    """What the device list shows of a served single-trial document (None: none served)."""
    if single_trial is None:
        return None
    scope = single_trial[documents.SCOPE][documents.SINGLE_TRIAL]
    return {
        "threshold_set_id": single_trial["threshold_set_id"],
        "version": single_trial["version"],
        "trial_id": scope["trial_id"],
        "not_after": scope["not_after"],
        "document_hash": documents.document_hash(single_trial),
    }
