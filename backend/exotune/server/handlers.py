"""Every 4xx is ``{"detail": "<a sentence>"}``: app errors, validation errors, unknown routes."""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.params import Form
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DBAPIError
from sqlalchemy.exc import TimeoutError as PoolTimeoutError
from starlette.exceptions import HTTPException

from .errors import AppError
from .schemas.common import CODE_HINT, CODE_PATTERN
from .services.overload import ServerBusyError, database_error

log = logging.getLogger(__name__)

PATTERN_HINTS = {CODE_PATTERN: CODE_HINT}
FORM_TYPES = ("application/x-www-form-urlencoded", "multipart/form-data")
MAX_PROBLEMS = 5
TOO_LARGE = "Invalid request: a number in it is too large for the database."
NUL_IN_TEXT = "Invalid request: text cannot contain the NUL character (\\u0000)."


def _field(loc: Sequence[Any]) -> str:
    where, *path = loc or ("body",)
    name = ".".join(str(part) for part in path)
    if where == "query":
        return f"query parameter '{name}'"
    if where == "path":
        return f"path parameter '{name}'"
    if where == "header":
        return f"header '{name}'"
    return f"'{name}'" if name else "the request body"


def _problem(error: dict[str, Any]) -> str:
    kind, loc, ctx = error.get("type", ""), tuple(error.get("loc", ())), error.get("ctx") or {}
    field = _field(loc)
    if kind == "missing":
        return f"{field} is required"
    if kind == "extra_forbidden":
        return f"{field} is not a known field"
    if kind == "string_pattern_mismatch":
        hint = PATTERN_HINTS.get(str(ctx.get("pattern")))
        return f"{field} must be {hint}" if hint else f"{field} must match {ctx.get('pattern')}"
    if kind in ("model_attributes_type", "dict_type", "model_type") and field == "the request body":
        return "the request body must be a JSON object"
    message = str(error.get("msg", "is not valid"))
    if message.startswith("Value error, "):
        message = message.removeprefix("Value error, ")
        return message if field == "the request body" else f"{field}: {message}"
    return f"{field}: {message[:1].lower()}{message[1:]}"


def describe_validation_errors(errors: Sequence[dict[str, Any]]) -> str:
    """One readable sentence naming the fields of a validation error list."""
    for error in errors:
        if error.get("type") == "json_invalid":
            reason = (error.get("ctx") or {}).get("error", "syntax error")
            position = error.get("loc", ("body", "?"))[-1]
            return f"The request body is not valid JSON ({reason} at character {position})."
    problems = list(dict.fromkeys(_problem(e) for e in errors))
    more = len(problems) - MAX_PROBLEMS
    text = "; ".join(problems[:MAX_PROBLEMS]) + (f"; and {more} more" if more > 0 else "")
    return f"Invalid request: {text}."


def _content_type_problem(request: Request, exc: RequestValidationError) -> str | None:
    """A sentence when the body failed because it was sent with the wrong content type."""
    body_field = getattr(request.scope.get("route"), "body_field", None)
    if body_field is None or not any(e.get("loc", ("",))[0] == "body" for e in exc.errors()):
        return None
    media_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
    if isinstance(body_field.field_info, Form):
        if media_type in FORM_TYPES:
            return None
        return (
            "This endpoint takes a form body (Content-Type: application/x-www-form-urlencoded), "
            f"not {media_type or 'a body without Content-Type'}."
        )
    if media_type == "application/json" or media_type.endswith("+json"):
        return None
    if not media_type and not isinstance(exc.body, bytes | str):
        return None  # nothing was sent: "the request body is required" says it better
    return (
        "This endpoint takes a JSON body (Content-Type: application/json), "
        f"not {media_type or 'a body without Content-Type'}."
    )


async def _app_error(_request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, AppError)
    return JSONResponse({"detail": exc.message}, status_code=exc.status_code, headers=exc.headers)


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    wrong_type = _content_type_problem(request, exc)
    if wrong_type is not None:
        return JSONResponse({"detail": wrong_type}, status_code=415)
    return JSONResponse({"detail": describe_validation_errors(exc.errors())}, status_code=422)


async def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, HTTPException)
    detail = str(exc.detail)
    if exc.status_code == 404 and detail == "Not Found":
        detail = f"There is no endpoint {request.url.path}; see /docs for the API."
    elif exc.status_code == 405 and detail == "Method Not Allowed":
        # No list of the allowed methods: Starlette's Allow header names only the first
        # route matching the path, not all of them.
        detail = f"{request.method} is not allowed on {request.url.path}; see /docs for the API."
    elif not detail.endswith("."):
        detail += "."
    return JSONResponse({"detail": detail}, status_code=exc.status_code, headers=exc.headers)


async def _database_error(_request: Request, exc: Exception) -> JSONResponse:
    """A passing database failure (locked, timed out, disconnected, PostgreSQL restarting) is
    a 503 to retry; a full disk a 507 (services/overload.py, ``database_error``).

    Any other database error is a bug: logged, and a 500 that says nothing was changed
    (the session dependency rolled the transaction back).
    """
    orig = getattr(exc, "orig", None)
    if getattr(orig, "sqlstate", None) == "22003":
        # numeric_value_out_of_range: a number of the request past the column (PostgreSQL)
        return JSONResponse({"detail": TOO_LARGE}, status_code=422)
    if "cannot contain NUL" in str(orig):  # psycopg refuses a NUL in text for PostgreSQL
        return JSONResponse({"detail": NUL_IN_TEXT}, status_code=422)
    refusal = database_error(exc)
    if refusal is not None:
        if not isinstance(refusal, ServerBusyError):
            log.error("database cannot take writes: %s", exc)  # an operator must act
        return JSONResponse(
            {"detail": refusal.message},
            status_code=refusal.status_code,
            headers=refusal.headers,
        )
    log.error("database error", exc_info=exc)
    return JSONResponse(
        {
            "detail": "Internal error in the database layer; nothing was changed. "
            "See the server log."
        },
        status_code=500,
    )


async def _integer_too_large(_request: Request, exc: Exception) -> JSONResponse:
    """An integer past 64 bits in a query or body reached SQLite, which raises OverflowError
    instead of finding nothing: the request is at fault (422). Any other OverflowError is a
    bug and stays a 500."""
    if "too large to convert to SQLite INTEGER" not in str(exc):
        raise exc
    return JSONResponse({"detail": TOO_LARGE}, status_code=422)


ERROR_SCHEMA = {
    "title": "Error",
    "type": "object",
    "properties": {"detail": {"type": "string", "description": "What went wrong, a sentence."}},
    "required": ["detail"],
    "additionalProperties": False,
}


def _document_errors(app: FastAPI) -> None:
    """Document the one error body in the OpenAPI schema: every 4xx/5xx is ``Error``.

    FastAPI would document 422 as its list of validation errors (``HTTPValidationError``),
    which this app never sends, and the other error statuses with no body at all.
    """
    build = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = build()
        schemas = schema.setdefault("components", {}).setdefault("schemas", {})
        for name in ("HTTPValidationError", "ValidationError"):
            schemas.pop(name, None)
        schemas["Error"] = ERROR_SCHEMA
        error = {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}}
        for operations in schema.get("paths", {}).values():
            for operation in operations.values():
                for status, response in operation.get("responses", {}).items():
                    if str(status)[0] in "45":
                        response["content"] = error
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def install_error_handlers(app: FastAPI) -> None:
    """Render every error the API can return as JSON with a readable ``detail``."""
    app.add_exception_handler(DBAPIError, _database_error)
    app.add_exception_handler(PoolTimeoutError, _database_error)
    app.add_exception_handler(AppError, _app_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(HTTPException, _http_error)
    app.add_exception_handler(OverflowError, _integer_too_large)
    _document_errors(app)
