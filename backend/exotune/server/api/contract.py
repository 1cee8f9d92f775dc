"""The device channel's machine-readable contract: ``/device/asyncapi.json``, ``/device/schemas``.

No login, like ``/openapi.json`` and ``/device/signing-key``: a device engineer reads them
before any device exists (docs/device-channel.md, section 6). The files are package data
(``exotune.server.contract``), served as they are; a name is looked up in the fixed table
:data:`~exotune.server.contract.SCHEMA_FILES`, never used as a path.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Response

from .. import contract
from ..errors import NotFoundError
from . import Responses, documented

router = APIRouter(prefix="/device", tags=["device contract"])

SCHEMA_TYPE = "application/schema+json"
#: The names, documented as an enum; any other is looked up too, and is a 404 (not a 422).
SchemaName = Annotated[
    str,
    Path(
        description="One of the published schemas.",
        json_schema_extra={"enum": sorted(contract.SCHEMA_FILES)},
    ),
]


def _file(media_type: str, text: str) -> Responses:
    return {200: {"description": text, "content": {media_type: {"schema": {"type": "object"}}}}}


@router.get(
    "/asyncapi.json",
    response_class=Response,
    responses=_file("application/json", "The AsyncAPI 3.0 document of the MQTT channel."),
)
def get_asyncapi() -> Response:
    """Return the AsyncAPI 3.0 document of the device channel's MQTT side (no login needed)."""
    return Response(contract.published_bytes(contract.ASYNCAPI_FILE), media_type="application/json")


@router.get(
    "/schemas/{name}.json",
    response_class=Response,
    responses=_file(SCHEMA_TYPE, "A JSON Schema (draft 2020-12) of the device channel.")
    | documented(status_404="No published schema has this name."),
)
def get_schema(name: SchemaName) -> Response:
    """Return one JSON Schema of the device channel, by name (no login needed)."""
    file_name = contract.SCHEMA_FILES.get(name)
    if file_name is None:
        names = ", ".join(sorted(contract.SCHEMA_FILES))
        raise NotFoundError(f"No device-channel schema is named {name!r}; there are: {names}.")
    return Response(contract.published_bytes(file_name), media_type=SCHEMA_TYPE)
