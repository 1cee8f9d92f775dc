"""Validators of the published device-channel contract, read from a running server.

Every real message is checked twice: against the JSON Schema file the server serves
(``/device/schemas/{name}.json``, draft 2020-12) and against the payload of its message in
the served AsyncAPI document (``/device/asyncapi.json``, its schemas read as draft-07, as
AsyncAPI tools read them). Format checking is on (``date-time`` needs rfc3339-validator).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from jsonschema import Draft7Validator, Draft202012Validator
from referencing import Registry, Resource
from referencing.jsonschema import DRAFT7

from exotune.server.contract import SCHEMA_FILES

from .helpers import API, Api

ASYNCAPI_URI = "urn:exotune:asyncapi"


@dataclass
class Contract:
    """The served schemas and AsyncAPI document, and validators made from them."""

    schemas: dict[str, dict[str, Any]]
    asyncapi: dict[str, Any]

    def file_validator(self, name: str) -> Draft202012Validator:
        schema = self.schemas[name]
        Draft202012Validator.check_schema(schema)
        return Draft202012Validator(schema, format_checker=Draft202012Validator.FORMAT_CHECKER)

    def message_validator(self, channel: str, message: str) -> Draft7Validator:
        """The payload schema of ``channel``'s ``message`` in the AsyncAPI document."""
        resource = Resource.from_contents(self.asyncapi, default_specification=DRAFT7)
        registry: Registry[Any] = Registry().with_resource(ASYNCAPI_URI, resource)
        found = _follow(registry, {"$ref": f"#/channels/{channel}/messages/{message}"})
        payload = found["payload"]
        resolved = payload
        if "$ref" in payload:  # "#/components/schemas/X": within the document
            resolved = {"$ref": ASYNCAPI_URI + payload["$ref"]}
        return Draft7Validator(
            resolved, registry=registry, format_checker=Draft7Validator.FORMAT_CHECKER
        )

    def check(
        self, name: str, value: Any, *, channel: str | None = None, message: str = ""
    ) -> None:
        """Raise ValidationError unless ``value`` is valid by the file (and the AsyncAPI)."""
        self.file_validator(name).validate(value)
        if channel is not None:
            self.message_validator(channel, message).validate(value)

    def errors(self, name: str, value: Any) -> list[str]:
        return [e.message for e in self.file_validator(name).iter_errors(value)]


def _follow(registry: Registry[Any], contents: Any) -> Any:
    """``contents`` with its references followed (AsyncAPI objects refer to components)."""
    while isinstance(contents, dict) and "$ref" in contents:
        contents = registry.resolver().lookup(ASYNCAPI_URI + contents["$ref"]).contents
    return contents


async def served_contract(api: Api) -> Contract:
    """The contract as ``api`` serves it (every published schema and the AsyncAPI)."""
    schemas = {}
    for name in SCHEMA_FILES:
        answer = await api.client.get(f"{API}/device/schemas/{name}.json")
        assert answer.status_code == 200, answer.text
        schemas[name] = answer.json()
    answer = await api.client.get(f"{API}/device/asyncapi.json")
    assert answer.status_code == 200
    return Contract(schemas, answer.json())
