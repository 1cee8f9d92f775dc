"""One router per resource, mounted under ``/api/v1``: parse, call one service, return a schema."""

from typing import Any

API_PREFIX = "/api/v1"

Responses = dict[int | str, dict[str, Any]]  # extra documented responses of a route


def documented(**by_status: str) -> Responses:
    """OpenAPI ``responses`` from ``status_NNN="description"`` keywords."""
    return {
        int(key.removeprefix("status_")): {"description": text} for key, text in by_status.items()
    }
