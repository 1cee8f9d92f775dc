"""``/audit`` (admin): read, filter and export the hash-chained audit log."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import asdict
from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request
from fastapi.responses import StreamingResponse

from ..db.engine import transaction
from ..deps import RequireAdmin, SessionDep
from ..errors import InvalidInputError
from ..handlers import NUL_IN_TEXT
from ..schemas.audit import AuditActionOut, AuditEventOut, AuditVerifyOut
from ..services import audit, audit_context, audit_export
from ..services.audit import AuditFilter
from . import documented

router = APIRouter(prefix="/audit", tags=["audit"])

_BAD_FILTER = documented(status_422="A date that is not ISO 8601, or 'from' not before 'to'.")


def _filters(
    entity_type: Annotated[str | None, Query(max_length=32, examples=["subject"])] = None,
    entity_id: Annotated[str | None, Query(max_length=64)] = None,
    action: Annotated[str | None, Query(max_length=64, examples=["auth.login_failed"])] = None,
    since: Annotated[
        str | None,
        Query(
            alias="from",
            max_length=40,
            description="At or after: an ISO date (that UTC day's start) or date and time.",
            examples=["2026-12-14"],
        ),
    ] = None,
    until: Annotated[
        str | None,
        Query(
            alias="to",
            max_length=40,
            description="Before: an ISO date and time, or a date (through that UTC day).",
            examples=["2026-12-14"],
        ),
    ] = None,
    include_logins: Annotated[
        bool,
        Query(description="false: leave out routine logins, logouts and session ends."),
    ] = True,
) -> AuditFilter:
    # Checked here, not by the database: an export's query runs once its body streams, too
    # late for the 422 a NUL gets elsewhere (PostgreSQL refuses NUL in text).
    if any("\x00" in (v or "") for v in (entity_type, entity_id, action, since, until)):
        raise InvalidInputError(NUL_IN_TEXT)
    return audit_export.audit_filter(
        entity_type=entity_type,
        entity_id=entity_id,
        action=action,
        since=since,
        until=until,
        include_logins=include_logins,
    )


@router.get("", responses=_BAD_FILTER)
def list_audit_events(
    session: SessionDep,
    _admin: RequireAdmin,
    where: Annotated[AuditFilter, Depends(_filters)],
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> list[AuditEventOut]:
    """List audit entries, newest first, filtered; each with the subject it concerns."""
    events = audit.list_events(session, where=where, limit=limit, offset=offset)
    found = audit_context.contexts(session, events)
    return [
        AuditEventOut.model_validate(e).model_copy(
            update=asdict(found.get(e.id, audit_context.NO_CONTEXT))
        )
        for e in events
    ]


@router.get("/actions")
def list_audit_actions(
    session: SessionDep,
    _admin: RequireAdmin,
    limit: Annotated[int, Query(ge=1, le=1000)] = 1000,
    offset: Annotated[int, Query(ge=0)] = 0,
) -> list[AuditActionOut]:
    """List the actions the log holds, by name, with their number of entries (paged like every
    list; the code's few dozen actions fit the first page)."""
    return [
        AuditActionOut(action=action, entries=count, login=action in audit.LOGIN_ACTIONS)
        for action, count in audit.action_counts(session, limit=limit, offset=offset)
    ]


def _download(
    request: Request, where: AuditFilter, suffix: str, media_type: str
) -> StreamingResponse:
    factory = request.app.state.sessions
    write = audit_export.json_lines if suffix == "jsonl" else audit_export.csv_lines

    def stream() -> Iterator[str]:
        with transaction(factory) as s:  # the request's session ends before the body is sent
            yield from write(s, where)

    filename = f"exotune-audit-{audit_export.stamp()}.{suffix}"
    return StreamingResponse(
        stream(),
        media_type=media_type,
        headers={"Content-Disposition": f'attachment; filename="{filename}"'},
    )


@router.get(
    "/export.jsonl",
    response_class=StreamingResponse,
    responses=_BAD_FILTER
    | {200: {"description": "JSON lines, oldest first.", "content": {"application/x-ndjson": {}}}},
)
def export_audit_jsonl(
    request: Request, _admin: RequireAdmin, where: Annotated[AuditFilter, Depends(_filters)]
) -> StreamingResponse:
    """Download the filtered log as JSON lines, oldest first, with the chain hashes."""
    return _download(request, where, "jsonl", "application/x-ndjson; charset=utf-8")


@router.get(
    "/export.csv",
    response_class=StreamingResponse,
    responses=_BAD_FILTER
    | {200: {"description": "CSV, oldest first.", "content": {"text/csv": {}}}},
)
def export_audit_csv(
    request: Request, _admin: RequireAdmin, where: Annotated[AuditFilter, Depends(_filters)]
) -> StreamingResponse:
    """Download the filtered log as CSV, oldest first, with the chain hashes."""
    return _download(request, where, "csv", "text/csv; charset=utf-8")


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
