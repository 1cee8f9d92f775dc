"""One router per resource, mounted under ``/api/v1``: parse, call one service, return a schema."""

from typing import Annotated, Any

from fastapi import Path, Query

from ..db.base import INT_MAX

API_PREFIX = "/api/v1"

#: An id or seq in a path: a larger number is a 422, not a database error (a 500).
PathInt = Annotated[int, Path(le=INT_MAX)]

#: ``limit`` and ``offset`` of a list. Lists that pages read whole (a trial's labels, a
#: subject's trials, the devices, …) default to the maximum; the others to 100.
MAX_PAGE = 1000
PageLimit = Annotated[int, Query(ge=1, le=MAX_PAGE, description="At most this many (1–1000).")]
PageOffset = Annotated[int, Query(ge=0, description="Skip this many first.")]

Responses = dict[int | str, dict[str, Any]]  # extra documented responses of a route


def documented(**by_status: str) -> Responses:
    """OpenAPI ``responses`` from ``status_NNN="description"`` keywords."""
    return {
        int(key.removeprefix("status_")): {"description": text} for key, text in by_status.items()
    }


#: Response headers a device acts on, declared on the statuses that carry them.
RETRY_AFTER = {
    "Retry-After": {
        "description": "Seconds to wait before sending the same request again.",
        "schema": {"type": "integer", "minimum": 0},
    }
}


def with_headers(responses: Responses, headers: dict[str, Any], *statuses: int) -> Responses:
    """``responses`` with ``headers`` declared on each of ``statuses`` (added if absent)."""
    out = {status: dict(doc) for status, doc in responses.items()}
    for status in statuses:
        doc = out.setdefault(status, {})
        doc["headers"] = doc.get("headers", {}) | headers
    return out
