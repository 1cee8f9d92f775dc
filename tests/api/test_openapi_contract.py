"""The served OpenAPI document is a valid OpenAPI 3.1 document whose schemas are all components.

``/openapi.json`` of the app (its lifespan run, as served) passes ``openapi-spec-validator``;
every ``$ref`` names a schema under ``components/schemas`` that is there, and no schema
brings ``$defs`` of its own (generators drop a body whose refs point inside the operation:
issue 22). The chunk upload documents both its bodies, JSON (``ChunkIn``) and binary EXO1,
and the header that goes with the binary one. docs/device-channel.md, "The OpenAPI contract
and generated clients".
"""

from __future__ import annotations

import asyncio
import copy
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from openapi_spec_validator import validate
from openapi_spec_validator.validation.exceptions import OpenAPIValidationError

from exotune.device.chunks import IN_FORCE_HEADER
from exotune.server.schemas.trials import ChunkIn
from exotune.server.settings import Settings

from .helpers import serving

CHUNK_PUT = ("/api/v1/device/trials/{trial_id}/chunks/{seq}", "put")
COMPONENT = "#/components/schemas/"


def served_document(data_dir: Path) -> dict[str, Any]:
    """``GET /openapi.json`` of the app on an SQLite database in ``data_dir``."""

    async def fetch() -> dict[str, Any]:
        async with serving(Settings(data_dir=data_dir)) as api:
            response = await api.client.get("/openapi.json")
            assert response.status_code == 200, response.text
            return dict(response.json())

    return asyncio.run(fetch())


@pytest.fixture(scope="module")
def document(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """The served document (read once: the tests below do not change it)."""
    return served_document(tmp_path_factory.mktemp("openapi") / "data")


def walk(node: object) -> Iterator[dict[str, Any]]:
    """Every JSON object inside ``node``, ``node`` included."""
    if isinstance(node, dict):
        yield node
        for value in node.values():
            yield from walk(value)
    elif isinstance(node, list):
        for value in node:
            yield from walk(value)


def test_the_served_document_is_valid_openapi_3_1(document: dict[str, Any]) -> None:
    assert document["openapi"].startswith("3.1.")
    validate(document)  # raises OpenAPIValidationError, naming the place


def test_the_validator_refuses_a_description_on_a_media_type(document: dict[str, Any]) -> None:
    """The check has teeth: the key of issue 22, put back, fails the document."""
    broken = copy.deepcopy(document)
    path, method = CHUNK_PUT
    binary = broken["paths"][path][method]["requestBody"]["content"]["application/octet-stream"]
    binary["description"] = "EXO1 little-endian layout, see docs/api.md."
    with pytest.raises(OpenAPIValidationError, match="description"):
        validate(broken)


def test_every_ref_is_a_component_schema_that_is_there(document: dict[str, Any]) -> None:
    schemas = document["components"]["schemas"]
    refs = {node["$ref"] for node in walk(document) if "$ref" in node}
    assert refs, "no $ref at all: the walk is broken"
    elsewhere = sorted(ref for ref in refs if not ref.startswith(COMPONENT))
    assert elsewhere == [], f"refs outside components/schemas: {elsewhere}"
    missing = sorted(ref for ref in refs if ref.removeprefix(COMPONENT) not in schemas)
    assert missing == [], f"refs to schemas the document does not list: {missing}"
    inlined = [node.get("title") for node in walk(document) if "$defs" in node]
    assert inlined == [], f"schemas that bring $defs of their own: {inlined}"


def test_the_chunk_upload_takes_json_or_binary(document: dict[str, Any]) -> None:
    path, method = CHUNK_PUT
    operation = document["paths"][path][method]
    body = operation["requestBody"]
    assert body["required"] is True
    assert body["content"] == {
        "application/json": {"schema": {"$ref": COMPONENT + "ChunkIn"}},
        "application/octet-stream": {
            "schema": {
                "type": "string",
                "format": "binary",
                "description": "EXO1 little-endian layout, see docs/api.md.",
            }
        },
    }
    listed = document["components"]["schemas"]["ChunkIn"]
    assert set(listed["properties"]) == set(ChunkIn.model_fields)
    header = {p["name"]: p for p in operation["parameters"] if p["in"] == "header"}
    assert header[IN_FORCE_HEADER]["schema"]["contentSchema"] == {"$ref": COMPONENT + "InForceIn"}
    for status in ("200", "201"):  # a re-send is acknowledged with the stored chunk too
        answer = operation["responses"][status]["content"]["application/json"]["schema"]
        assert answer == {"$ref": COMPONENT + "ChunkOut"}


@pytest.mark.parametrize(
    ("path", "method", "header", "statuses"),
    [
        ("/api/v1/device/state", "get", "ETag", ("200", "304")),
        ("/api/v1/device/state", "get", "Retry-After", ("429",)),
        (*CHUNK_PUT, "Retry-After", ("429", "503", "507")),
    ],
)
def test_the_headers_a_device_acts_on_are_declared(
    document: dict[str, Any], path: str, method: str, header: str, statuses: tuple[str, ...]
) -> None:
    """A generated client learns of the twin's ETag and of Retry-After from the document."""
    responses = document["paths"][path][method]["responses"]
    for status in statuses:
        declared = responses[status].get("headers", {})
        assert header in declared, (path, status, sorted(responses))
        assert declared[header]["schema"]["type"] in ("string", "integer")
    if header == "ETag":
        assert responses["200"]["content"]["application/json"]["schema"]["$ref"].endswith("TwinOut")
