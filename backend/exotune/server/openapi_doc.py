"""The served OpenAPI document (``/openapi.json``): the schemas of bodies routes read themselves.

FastAPI lists under ``components/schemas`` the models of the parameters it parses. A route
that reads its body itself (the chunk upload takes JSON or binary EXO1: api/ingest.py)
documents it by hand in ``openapi_extra``; there its JSON schema is a ``$ref`` made by
:func:`component`, and :func:`install` adds that model's schema, and the schemas it refers
to, under ``components/schemas``. Inlined instead, a model's schema brings its own
``$defs``, refers to them as ``#/$defs/…`` from inside an operation, and generated clients
drop the body (docs/device-channel.md, "The OpenAPI contract and generated clients").
The document's one error body is handlers.py's (``_document_errors``).
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.constants import REF_TEMPLATE
from pydantic import BaseModel
from pydantic.json_schema import models_json_schema

#: The models that :func:`component` referred to, by schema name (filled as routers import).
_BODY_MODELS: dict[str, type[BaseModel]] = {}


def component(model: type[BaseModel]) -> dict[str, str]:
    """A ``$ref`` to ``model``'s schema under ``components/schemas``, which :func:`install` adds."""
    _BODY_MODELS[model.__name__] = model
    return {"$ref": REF_TEMPLATE.format(model=model.__name__)}


def add_components(schemas: dict[str, Any], models: Iterable[type[BaseModel]]) -> None:
    """Add the validation schemas of ``models``, and of the models they use, to ``schemas``.

    A name FastAPI has listed already (``Mode``) must have the same schema: two different
    schemas under one name would make one of the documented bodies wrong.
    """
    _, top = models_json_schema([(m, "validation") for m in models], ref_template=REF_TEMPLATE)
    for name, schema in top.get("$defs", {}).items():
        listed = schemas.setdefault(name, schema)
        if listed != schema:
            raise RuntimeError(f"Two schemas named {name!r} in the OpenAPI document.")


def install(app: FastAPI) -> None:
    """Serve a document whose hand-documented bodies refer to schemas it lists."""
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        add_components(schema["components"]["schemas"], _BODY_MODELS.values())
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
