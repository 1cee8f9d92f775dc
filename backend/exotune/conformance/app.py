"""The kit's HTTP server: the device channel's REST side, served from a :class:`Wire`.

Routes (docs/device-channel.md, section 2; docs/api.md, "Device ingestion"):
``GET /api/v1/device/signing-key``, ``GET /api/v1/time``, ``GET /api/v1/device/state``
(``?wait=N`` with ``If-None-Match``: held until the desired state changes, else 304),
``POST /api/v1/device/state/reported`` (validated by the server's ``ReportIn``) and
``PUT /api/v1/device/trials/{trial_id}/chunks/{seq}`` (JSON or EXO1). The chunk stream
(``/api/v1/device/stream``) is not served: its upgrade is refused (403), on which a device
falls back to PUT, as it must with a server or proxy without the stream.
"""

from __future__ import annotations

import asyncio
import logging
import socket
import threading
import time
from typing import Any

import uvicorn
from pydantic import ValidationError
from starlette.applications import Starlette
from starlette.exceptions import HTTPException
from starlette.middleware import Middleware
from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route
from starlette.types import Receive, Scope, Send

from ..device.chunks import IN_FORCE_HEADER
from ..server.middleware import BodyLimitMiddleware
from ..server.schemas.twin import ReportIn
from ..server.settings import Settings
from .wire import Fault, StoredChunk, Wire, iso

API = "/api/v1"
MAX_WAIT_S = 60.0
MAX_BODY_BYTES = Settings.model_fields["max_body_bytes"].default
_NO_CACHE = {"Cache-Control": "no-store"}


class DroppedConnection(Exception):
    """Raised after a response has started: the server closes the connection (a fault)."""


class _QuietDrops(logging.Filter):
    """Keep uvicorn's log free of the kit's own dropped connections."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        return not isinstance(exc, DroppedConnection)


def _authorized(wire: Wire, request: Request) -> bool:
    return request.headers.get("authorization", "") == f"Bearer {wire.token}"


def _unauthorized() -> JSONResponse:
    return JSONResponse({"detail": "This device token is not valid."}, status_code=401)


def _matches(if_none_match: str, etag: str) -> bool:
    tags = [t.strip().removeprefix("W/") for t in if_none_match.split(",")]
    return "*" in tags or etag in tags


def create_app(wire: Wire, *, closing: threading.Event) -> Starlette:
    """The kit's ASGI app over ``wire``."""

    async def signing_key(_request: Request) -> JSONResponse:
        return JSONResponse(wire.public_info)

    async def server_time(_request: Request) -> JSONResponse:
        now = time.time()
        return JSONResponse({"server_time_s": now, "iso": iso(now)})

    async def state(request: Request) -> Response:
        if not _authorized(wire, request):
            return _unauthorized()
        try:
            wait_s = float(request.query_params.get("wait", "0"))
        except ValueError:
            wait_s = -1.0
        if not 0 <= wait_s <= MAX_WAIT_S:
            return JSONResponse({"detail": "wait must be 0–60 seconds."}, status_code=422)
        body, etag, generation = wire.twin()
        held = request.headers.get("if-none-match")
        if held is not None and _matches(held, etag):
            deadline = time.monotonic() + wait_s
            while time.monotonic() < deadline and wire.generation == generation:
                if closing.is_set() or await request.is_disconnected():
                    break
                await asyncio.sleep(0.02)
            body, etag, _ = wire.twin(count=False)
            if _matches(held, etag):
                return Response(status_code=304, headers={"ETag": etag} | _NO_CACHE)
        return JSONResponse(body, headers={"ETag": etag} | _NO_CACHE)

    async def reported(request: Request) -> JSONResponse:
        if not _authorized(wire, request):
            return _unauthorized()
        try:
            report = ReportIn.model_validate_json(await request.body())
        except ValidationError as exc:
            first = exc.errors(include_url=False)[0]
            detail = f"{'.'.join(str(p) for p in first['loc'])}: {first['msg']}"
            wire.refuse_report(detail)
            return JSONResponse({"detail": detail}, status_code=422)
        return JSONResponse(wire.take_report(report.model_dump(mode="json")))

    routes = [
        Route(f"{API}/device/signing-key", signing_key, methods=["GET"]),
        Route(f"{API}/time", server_time, methods=["GET"]),
        Route(f"{API}/device/state", state, methods=["GET"]),
        Route(f"{API}/device/state/reported", reported, methods=["POST"]),
        Route(
            f"{API}/device/trials/{{trial_id:int}}/chunks/{{seq:int}}",
            ChunkEndpoint(wire),
            methods=["PUT"],
        ),
    ]
    # The production server's limit on a body (settings.max_body_bytes): a device that sends
    # more is answered 413, and the kit never holds a body of gigabytes in memory.
    limit = Middleware(BodyLimitMiddleware, max_body_bytes=MAX_BODY_BYTES)
    return Starlette(
        routes=routes, middleware=[limit], exception_handlers={HTTPException: _http_error}
    )


async def _http_error(_request: Request, exc: Exception) -> JSONResponse:
    """An HTTPException (a body over the limit, read in a route) as the server's JSON."""
    assert isinstance(exc, HTTPException)
    return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=exc.headers)


class ChunkEndpoint:
    """``PUT …/chunks/{seq}`` as a plain ASGI app: a fault may close the connection mid-answer."""

    def __init__(self, wire: Wire) -> None:
        self.wire = wire

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        request = Request(scope, receive)
        if not _authorized(self.wire, request):
            await _unauthorized()(scope, receive, send)
            return
        media_type = request.headers.get("content-type", "").split(";")[0].strip().lower()
        body = await request.body()
        params = scope["path_params"]
        upload, stored = self.wire.take_chunk(
            int(params["trial_id"]),
            int(params["seq"]),
            media_type,
            body,
            request.headers.get(IN_FORCE_HEADER),
        )
        if upload.fault is Fault.DROP:
            start = {"type": "http.response.start", "status": 201, "headers": []}
            await send(start | {"headers": [(b"content-length", b"200")]})
            raise DroppedConnection(f"chunk {upload.seq}: stored, connection dropped")
        if upload.fault is Fault.BUSY:
            detail = "The kit is busy (a test of re-sending): send this chunk again."
            answer = JSONResponse({"detail": detail}, status_code=503, headers={"Retry-After": "1"})
        elif stored is not None and upload.status in (200, 201):
            answer = JSONResponse(_chunk_out(upload.trial_id, stored), status_code=upload.status)
        else:
            answer = JSONResponse({"detail": upload.detail}, status_code=upload.status)
        await answer(scope, receive, send)


def _chunk_out(trial_id: int, stored: StoredChunk) -> dict[str, Any]:
    """The PUT's answer body (the server's ``ChunkOut``)."""
    return {
        "trial_id": trial_id,
        "seq": stored.seq,
        "n_samples": stored.n_samples,
        "t0_s": stored.t0_s,
        "sample_rate_hz": stored.sample_rate_hz,
        "content_hash": stored.content_hash,
        "received_at": iso(time.time()),
    }


class KitServer:
    """The kit's app under uvicorn, in a thread of this process, on a socket bound at once."""

    def __init__(self, wire: Wire, *, host: str, port: int) -> None:
        self.closing = threading.Event()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.host, self.port = self.sock.getsockname()[:2]
        config = uvicorn.Config(
            create_app(wire, closing=self.closing),
            log_level="warning",
            access_log=False,
            lifespan="off",
            timeout_graceful_shutdown=2,
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [self.sock]}, name="conformance-kit"
        )
        logging.getLogger("uvicorn.error").addFilter(_QuietDrops())

    @property
    def url(self) -> str:
        """The base URL the device is given."""
        return f"http://{self.host}:{self.port}"

    def start(self, timeout_s: float = 10.0) -> KitServer:
        """Serve from a thread; return once uvicorn listens."""
        self.thread.start()
        deadline = time.monotonic() + timeout_s
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError(f"the conformance server did not start on {self.url}")
            time.sleep(0.02)
        return self

    def stop(self) -> None:
        """Stop serving (held long-polls are answered first)."""
        self.closing.set()
        self.server.should_exit = True
        self.thread.join(timeout=10)
        self.sock.close()
