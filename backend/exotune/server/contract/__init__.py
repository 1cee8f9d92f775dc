"""The device channel's machine-readable contract: JSON Schemas and the AsyncAPI document.

What a device engineer builds against besides the OpenAPI document (docs/device-channel.md,
section 6): JSON Schema (draft 2020-12) files for the signed threshold document, the twin,
the report and the MQTT messages, and an AsyncAPI 3.0 document of the MQTT channel. They
are files in ``published/`` (package data, served by api/contract.py from an installed
package as they are), written by ``python -m exotune.server.contract`` from the code that
defines each message (schemas.py, asyncapi.py); tests/api/test_contract_schemas.py fails
when a file differs from what the code writes now, so they cannot drift from it.

:data:`PUBLISHED` is the one table of what is served: a name outside it is a 404, so no
request names a path.
"""

from __future__ import annotations

from importlib import resources

#: Served name → file in ``published/`` (``GET /api/v1/device/schemas/{name}.json``).
SCHEMA_FILES: dict[str, str] = {
    "threshold-document": "threshold-document.schema.json",
    "single-trial-document": "single-trial-document.schema.json",
    "device-state": "device-state.schema.json",
    "reported-state": "reported-state.schema.json",
    "chunk": "chunk.schema.json",
    "mqtt-desired": "mqtt-desired.schema.json",
    "mqtt-ack": "mqtt-ack.schema.json",
}
ASYNCAPI_FILE = "asyncapi.json"
PUBLISHED = "published"


def published_bytes(file_name: str) -> bytes:
    """The bytes of one published file (``file_name`` from :data:`SCHEMA_FILES` or the AsyncAPI)."""
    return resources.files(__name__).joinpath(PUBLISHED, file_name).read_bytes()
