"""``/audit`` (admin): read the hash-chained audit log."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query

from ..deps import RequireAdmin, SessionDep
from ..schemas.audit import AuditEventOut, AuditVerifyOut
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


@router.get("/verify")
def verify_audit_chain(session: SessionDep, _admin: RequireAdmin) -> AuditVerifyOut:
    """Walk the audit chain and report whether every entry matches its hash."""
    report = audit.verify_chain(session)
    return AuditVerifyOut(
        ok=report.ok,
        entries=report.entries,
        detail=audit.describe(report),
        broken_id=report.broken_id,
        head_hash=report.head_hash,
    )
