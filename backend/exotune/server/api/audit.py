"""``/audit`` (admin): read the hash-chained audit log."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from ..deps import RequireAdmin, SessionDep
from ..schemas.audit import AuditEventOut
from ..services import audit

router = APIRouter(prefix="/audit", tags=["audit"])


@router.get("")
def list_audit_events(
    session: SessionDep,
    _admin: RequireAdmin,
    entity_type: Annotated[str | None, Query(max_length=32, examples=["subject"])] = None,
    entity_id: Annotated[str | None, Query(max_length=64)] = None,
    action: Annotated[str | None, Query(max_length=64, examples=["auth.login_failed"])] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> list[AuditEventOut]:
    """List audit entries, newest first, optionally of one entity or action."""
    events = audit.list_events(
        session,
        entity_type=entity_type,
        entity_id=entity_id,
        action=action,
        limit=limit,
        offset=offset,
    )
    return [AuditEventOut.model_validate(e) for e in events]
