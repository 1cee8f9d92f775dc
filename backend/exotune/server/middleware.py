"""HTTP middleware of the app's own: the body size limit and the headers every answer carries.

- :class:`BodyLimitMiddleware` refuses request bodies larger than ``settings.max_body_bytes``
  with 413, before parsing.
- :class:`NoSniffMiddleware` adds ``X-Content-Type-Options: nosniff`` to every HTTP answer, so
  a browser never takes a JSON or CSV body for HTML or script.
"""

from __future__ import annotations

import json

from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send


def _limit_text(limit: int) -> str:
    if limit >= 1024 * 1024:
        return f"{limit} bytes ({limit / (1024 * 1024):.1f} MiB)"
    return f"{limit} bytes"


class BodyTooLargeError(HTTPException):
    """The body grew past the limit while it was read (a chunked or lying upload)."""

    def __init__(self, limit: int) -> None:
        super().__init__(
            status_code=413,
            detail="The request body is too large: this server accepts at most "
            f"{_limit_text(limit)}.",
        )


class BodyLimitMiddleware:
    """Check ``Content-Length`` up front and count the bytes actually streamed.

    A declared length over the limit is answered at once, without reading the body.
    A body that grows over the limit while being read raises ``BodyTooLargeError``
    (an HTTPException, so FastAPI's body reading passes it on to the error handler);
    either way nothing reaches a route, so nothing is written.
    """

    def __init__(self, app: ASGIApp, *, max_body_bytes: int) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_body_bytes
        declared = dict(scope.get("headers", ())).get(b"content-length")
        if declared is not None:
            try:
                length = int(declared)
            except ValueError:
                await _reply(send, 400, "The Content-Length header is not a number.")
                return
            if length > limit:
                await _reply(send, 413, BodyTooLargeError(limit).detail)
                return
        received = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLargeError(limit)
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except BodyTooLargeError as exc:  # read outside a route (no handler caught it)
            if started:
                raise
            await _reply(send, 413, exc.detail)


async def _reply(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode("utf-8")
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode("ascii")),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


class NoSniffMiddleware:
    """``X-Content-Type-Options: nosniff`` on every HTTP response that does not set it."""

    HEADER = (b"x-content-type-options", b"nosniff")

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def with_header(message: Message) -> None:
            if message["type"] == "http.response.start":
                headers = list(message.get("headers", []))
                if all(name.lower() != self.HEADER[0] for name, _ in headers):
                    headers.append(self.HEADER)
                message = {**message, "headers": headers}
            await send(message)

        await self.app(scope, receive, with_header)
