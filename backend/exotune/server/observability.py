"""Request ids, JSON log lines and the access log (docs/deployment.md, Observability).

``RequestObservabilityMiddleware`` gives every request an id (a sane incoming
``X-Request-ID``, else a new one), answers it as ``X-Request-ID``, keeps it in a context
variable for the request's log records (``RequestContextFilter`` copies it onto each), writes
one access line per request and counts the request in the app's ``Metrics``.

Log lines name the route *template* (``/api/v1/trials/{trial_id}``), never the raw URL:
a raw path carries ids and a query string may carry a token.
"""

from __future__ import annotations

import json
import logging
import re
import sys
import time
import uuid
from contextvars import ContextVar
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import IO, TYPE_CHECKING, Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

if TYPE_CHECKING:
    from .metrics import Metrics

ACCESS_LOGGER = "exotune.access"
REQUEST_ID_HEADER = "X-Request-ID"
UNMATCHED = "unmatched"  # the route label of a request no route took (404s of any path)
METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
# An incoming id is kept when it looks like one (uuid, ulid, hex, a proxy's id); anything
# else (too long, spaces, an email, control characters) is replaced by a new id.
_SANE_REQUEST_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._:-]{0,127}")
_CONTEXT_FIELDS = ("request_id", "method", "route")
_LINE_FIELDS = (*_CONTEXT_FIELDS, "status", "duration_ms")

access_log = logging.getLogger(ACCESS_LOGGER)


def _access_level(status: int) -> int:
    """INFO, but DEBUG for a 304: "nothing changed" is what a fleet's polls mostly answer.

    Those answers are counted in /metrics; as log lines they would be most of the log (a
    device polling its unchanged twin) and a fifth of the cost of answering them.
    """
    return logging.DEBUG if status == 304 else logging.INFO


def route_template(scope: Scope, root_path_before: str = "") -> str:
    """The path template of the route that took the request, or ``"unmatched"``.

    A route of an included router may know its path without the router's prefix (newer
    FastAPI): the prefix is the part of the raw path before the part the route matched,
    and our prefixes are literal (``/api/v1``), so no id comes with it. A mount (``/static``)
    shows as its prefix and ``/{path}``.
    """
    route = scope.get("route")
    template = getattr(route, "path", None)
    path = str(scope.get("path", ""))
    if isinstance(template, str):
        regex = getattr(route, "path_regex", None)
        if regex is None or regex.match(path):
            return template
        for start in (i for i, char in enumerate(path) if char == "/" and i > 0):
            if regex.match(path[start:]):
                return path[:start] + template
        return template
    mounted = str(scope.get("root_path", ""))[len(root_path_before) :]
    return f"{mounted}/{{path}}" if mounted else UNMATCHED


def request_method(scope: Scope) -> str:
    """The request's method, or ``OTHER`` for one outside the usual set (bounded labels)."""
    method = str(scope.get("method", "")).upper()
    return method if method in METHODS else "OTHER"


@dataclass(frozen=True)
class RequestContext:
    """What every log record of one request carries; the route is read once routing ran."""

    request_id: str
    method: str
    scope: Scope
    root_path: str

    @property
    def route(self) -> str:
        """The route template (``unmatched`` before routing or when nothing matched)."""
        return route_template(self.scope, self.root_path)


_current: ContextVar[RequestContext | None] = ContextVar("exotune_request", default=None)


def incoming_request_id(scope: Scope) -> str:
    """The client's ``X-Request-ID`` when it is sane, else a new random id."""
    for name, value in scope.get("headers", ()):
        if name == b"x-request-id":
            candidate = str(value.decode("latin-1")).strip()
            if _SANE_REQUEST_ID.fullmatch(candidate):
                return candidate
            break
    return uuid.uuid4().hex


class RequestObservabilityMiddleware:
    """Request id in, ``X-Request-ID`` out, an access line and request metrics for each."""

    def __init__(self, app: ASGIApp, *, metrics: Metrics | None = None) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        request_id = incoming_request_id(scope)
        method = request_method(scope) if scope["type"] == "http" else "WEBSOCKET"
        context = RequestContext(request_id, method, scope, str(scope.get("root_path", "")))
        token = _current.set(context)
        try:
            if scope["type"] == "websocket":
                await self._websocket(context, scope, receive, send)
                return
            await self._http(context, scope, receive, send)
        finally:
            _current.reset(token)

    async def _http(
        self, context: RequestContext, scope: Scope, receive: Receive, send: Send
    ) -> None:
        header = (b"x-request-id", context.request_id.encode("ascii"))
        status = 500  # unless a response starts: an exception that escaped every handler
        started = time.perf_counter()

        async def send_with_id(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
                headers = [h for h in message.get("headers", ()) if h[0].lower() != header[0]]
                message = {**message, "headers": [*headers, header]}
            await send(message)

        try:
            await self.app(scope, receive, send_with_id)
        finally:
            duration_s = time.perf_counter() - started
            route = context.route
            if self.metrics is not None:
                self.metrics.observe_request(
                    method=context.method, route=route, status=status, duration_s=duration_s
                )
            duration_ms = round(duration_s * 1000, 2)
            access_log.log(
                _access_level(status),
                "%s %s %s %.1f ms",
                context.method,
                route,
                status,
                duration_ms,
                extra={"status": status, "duration_ms": duration_ms},
            )

    async def _websocket(
        self, context: RequestContext, scope: Scope, receive: Receive, send: Send
    ) -> None:
        """One access line when the socket ends (how, after how long); open-socket metrics."""
        close_code: int | None = None  # None: it ended without a close frame (an error)
        accepted = False
        started = time.perf_counter()

        async def receive_close() -> Message:  # the client's close
            nonlocal close_code
            message = await receive()
            if message["type"] == "websocket.disconnect" and close_code is None:
                close_code = int(message.get("code", 1005))
            return message

        async def send_close(message: Message) -> None:  # acceptance, the server's close
            nonlocal accepted, close_code
            if message["type"] == "websocket.accept":
                accepted = True
                if self.metrics is not None:
                    self.metrics.websocket_opened(context.route)
            elif message["type"] == "websocket.close" and close_code is None:
                close_code = int(message.get("code", 1000))
            elif message["type"] == "websocket.http.response.start":
                close_code = int(message["status"])  # refused with an HTTP answer
            await send(message)

        try:
            await self.app(scope, receive_close, send_close)
        finally:
            duration_s = time.perf_counter() - started
            route, code = context.route, close_code if close_code is not None else 1011
            if self.metrics is not None:
                self.metrics.websocket_closed(route, code=code, was_open=accepted)
            access_log.info(
                "WEBSOCKET %s %s %s after %.1f s",
                route,
                "closed" if accepted else "refused",
                code,
                duration_s,
                extra={"status": code, "duration_ms": round(duration_s * 1000, 2)},
            )


class RequestContextFilter(logging.Filter):
    """Copy the current request's id, method and route template onto each record."""

    def filter(self, record: logging.LogRecord) -> bool:
        """Add the fields (a record's own ``extra`` wins); never drop a record."""
        context = _current.get()
        if context is not None:
            for name in _CONTEXT_FIELDS:
                if not hasattr(record, name):
                    setattr(record, name, getattr(context, name))
        return True


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and the request's fields."""

    def format(self, record: logging.LogRecord) -> str:
        """The record as one line of JSON (fields that are not set are left out)."""
        line: dict[str, Any] = {
            "time": datetime.fromtimestamp(record.created, UTC).isoformat(timespec="milliseconds"),
            "level": record.levelname,
            "logger": record.name,
            "pid": record.process,  # which of several API or worker processes wrote it
            "message": record.getMessage(),
        }
        for name in _LINE_FIELDS:
            value = getattr(record, name, None)
            if value is not None:
                line[name] = value
        if record.exc_info:
            line["exc"] = self.formatException(record.exc_info)
        elif record.exc_text:
            line["exc"] = record.exc_text
        return json.dumps(line, ensure_ascii=False, default=str)


def json_handler(stream: IO[str] | None = None) -> logging.Handler:
    """A handler writing JSON lines (with the request fields) to ``stream`` (stderr)."""
    handler = logging.StreamHandler(stream if stream is not None else sys.stderr)
    handler.setFormatter(JsonFormatter())
    handler.addFilter(RequestContextFilter())
    return handler


def configure_logging(log_format: str, *, level: int = logging.INFO) -> None:
    """For ``json``: every log record of the process as a JSON line on stderr.

    The root logger gets the one handler; uvicorn's loggers pass their records up to it
    (the server is then run with ``log_config=None, access_log=False``: our access line
    replaces uvicorn's, which shows the raw URL). ``text`` leaves uvicorn's own logging.
    """
    if log_format != "json":
        return
    root = logging.getLogger()
    for handler in list(root.handlers):
        root.removeHandler(handler)
    root.addHandler(json_handler())
    root.setLevel(level)
    for name in ("uvicorn", "uvicorn.error"):
        logger = logging.getLogger(name)
        logger.handlers.clear()
        logger.propagate = True
    uvicorn_access = logging.getLogger("uvicorn.access")
    uvicorn_access.handlers.clear()
    uvicorn_access.propagate = False
    uvicorn_access.disabled = True


def uvicorn_log_options(log_format: str) -> dict[str, Any]:
    """``uvicorn.run`` keywords for ``log_format``: for json, no logging of uvicorn's own."""
    return {"log_config": None, "access_log": False} if log_format == "json" else {}
