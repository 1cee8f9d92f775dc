"""The filtered audit log: a request's filters, and the entries as JSON lines or CSV.

An export is in chain order (oldest first) and carries every entry's ``prev_hash`` and
``hash``, so that it can be checked offline (docs/api.md, "Audit log"). A JSON line holds the
seven hashed fields exactly as hashed (``at`` in the hashed form), the row id, both hashes
and, outside the hash, the subject the entry concerns. The CSV is for reading in a
spreadsheet: a cell that would start a formula is prefixed with ``'`` (codes.spreadsheet_cell),
so verify from the JSON lines. Both are written a batch of entries at a time, never whole.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterator
from datetime import UTC, date, datetime, time, timedelta
from typing import Any

from sqlalchemy.orm import Session

from ..db.base import utcnow
from ..db.models import AuditEventRow
from ..errors import InvalidInputError
from .audit import AuditFilter, canonical_json, format_time, iter_events
from .audit_context import NO_CONTEXT, EntryContext, contexts
from .codes import spreadsheet_cell

BATCH = 500
CSV_COLUMNS = (
    "id", "at", "actor", "action", "entity_type", "entity_id", "subject_code",
    "before", "after", "prev_hash", "hash",
)  # fmt: skip


def _instant(text: str, name: str, *, end: bool) -> datetime:
    """An ISO date (a whole UTC day: its start, or the next day's start if ``end``) or datetime."""
    try:
        day = _day(text)  # any ISO date form (2026-12-14, 20261214, 2026-W51-1): a whole day
        if day is not None:
            return datetime.combine(day + timedelta(days=1 if end else 0), time(), UTC)
        at = datetime.fromisoformat(text)
    except ValueError:
        raise InvalidInputError(
            f"'{name}' must be an ISO date (2026-12-14) or date and time "
            f"(2026-12-14T18:07:00Z); got {text!r}."
        ) from None
    except OverflowError:  # 9999-12-31 as 'to': its next day's start is past year 9999
        raise _out_of_range(text, name) from None
    try:
        return at.replace(tzinfo=UTC) if at.tzinfo is None else at.astimezone(UTC)
    except OverflowError:  # 0001-01-01T00:00+01:00 is before year 1 in UTC
        raise _out_of_range(text, name) from None


def _day(text: str) -> date | None:
    try:
        return date.fromisoformat(text)
    except ValueError:
        return None


def _out_of_range(text: str, name: str) -> InvalidInputError:
    return InvalidInputError(
        f"'{name}' ({text}) lies outside the years 1 to 9999 in UTC; leave it out for no bound."
    )


def audit_filter(
    *,
    entity_type: str | None = None,
    entity_id: str | None = None,
    action: str | None = None,
    since: str | None = None,
    until: str | None = None,
    include_logins: bool = True,
) -> AuditFilter:
    """The filter of a list or export request; 422 on a bad date or a range that ends first."""
    start = _instant(since, "from", end=False) if since else None
    stop = _instant(until, "to", end=True) if until else None
    if start is not None and stop is not None and start >= stop:
        raise InvalidInputError(
            f"'from' ({since}) must be before 'to' ({until}): the range holds no time."
        )
    return AuditFilter(
        entity_type=entity_type,
        entity_id=entity_id,
        action=action,
        since=start,
        until=stop,
        include_logins=include_logins,
    )


def _batches(
    session: Session, where: AuditFilter
) -> Iterator[list[tuple[AuditEventRow, EntryContext]]]:
    batch: list[AuditEventRow] = []

    def resolved() -> list[tuple[AuditEventRow, EntryContext]]:
        found = contexts(session, batch)
        return [(event, found.get(event.id, NO_CONTEXT)) for event in batch]

    for event in iter_events(session, where=where, batch=BATCH):
        batch.append(event)
        if len(batch) == BATCH:
            yield resolved()
            batch = []
    if batch:
        yield resolved()


def _entry(event: AuditEventRow, context: EntryContext) -> dict[str, Any]:
    return {
        "id": event.id,
        "at": format_time(event.at),
        "actor": event.actor,
        "action": event.action,
        "entity_type": event.entity_type,
        "entity_id": event.entity_id,
        "before": event.before,
        "after": event.after,
        "prev_hash": event.prev_hash,
        "hash": event.hash,
        "subject_code": context.subject_code,
    }


def json_lines(session: Session, where: AuditFilter) -> Iterator[str]:
    """The matching entries as JSON lines, oldest first."""
    for batch in _batches(session, where):
        yield "".join(json.dumps(_entry(*pair), ensure_ascii=False) + "\n" for pair in batch)


def csv_lines(session: Session, where: AuditFilter) -> Iterator[str]:
    """The matching entries as CSV (a header, then one row each), oldest first."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\r\n")

    def flush() -> str:
        text = buffer.getvalue()
        buffer.seek(0)
        buffer.truncate()
        return text

    writer.writerow(CSV_COLUMNS)
    yield flush()
    for batch in _batches(session, where):
        for pair in batch:
            entry = _entry(*pair)
            for key in ("before", "after"):
                entry[key] = None if entry[key] is None else canonical_json(entry[key])
            writer.writerow(
                "" if entry[key] is None else spreadsheet_cell(str(entry[key]))
                for key in CSV_COLUMNS
            )
        yield flush()


def stamp() -> str:
    """The export's time in its file name: ``20261214T180709Z``."""
    return utcnow().strftime("%Y%m%dT%H%M%SZ")
