"""Admission of API requests: never more at once than the connection pool can serve.

Why (issue 17 #4): a request takes its pooled database connection in its first dependency
(the login check) and keeps it until it ends, while it waits for a worker thread for its
endpoint. With 40 threads and 15-20 connections, 100-200 concurrent requests left every
connection held by requests waiting for a thread, and every thread waiting for a connection:
nothing was answered until the pool timeout (200 concurrent observer requests: 0 answers in
90 s). Two limits, both in the event loop, before any thread or connection is taken:

- **per caller** (a bearer token, a session cookie or, without either, the client address):
  at most ``api_max_inflight_per_caller`` requests at once; more get 429 with
  ``Retry-After`` at once, so one caller cannot fill the process. Device chunk uploads are
  not counted per caller: ingestion has its own limits per device and per process
  (``services/overload.py``: a chunk rate per device, 16 uploads in hand per process);
- **per process**: at most ``api_max_concurrent`` requests hold a database session at once
  (default: the pool's size + overflow, less two for the work that runs beside requests: job
  progress, twin checks). The place is taken by the request's database session itself
  (:class:`Places`, a dependency of ``deps.get_session``), so only once the request needs the
  database: after its body has arrived (a client that sends its body slowly holds a socket, not
  a place) and only for the endpoint's own work (a job's event stream gives its place back
  before streaming). A request waits up to ``api_admission_wait_s`` for a place, in the event
  loop, then gets 503 with ``Retry-After``.

The per-caller count runs from the request's start to its last byte. Not counted per caller
(they last long and hold no connection or thread while they wait): a device long-poll that
waits (``GET /device/state?wait=N`` with ``If-None-Match``, at most two per device anyway) and
a tuning job's server-sent events (``GET /tuning-jobs/{id}/events``); nor anything outside
``/api/`` (health, metrics, the dashboard's files). WebSockets are not HTTP requests here.
The counters live in the process: behind a proxy each process applies them to what it
receives.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import re
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager

from starlette.types import ASGIApp, Receive, Scope, Send

from .api import API_PREFIX
from .services.overload import ServerBusyError

#: Connections left for what runs beside requests (job progress, twin re-checks, readyz).
POOL_RESERVE = 2
RETRY_AFTER_S = 1
_LONG_POLL = f"{API_PREFIX}/device/state"
_CHUNKS = f"{API_PREFIX}/device/trials/"
_EVENTS = re.compile(re.escape(API_PREFIX) + r"/tuning-jobs/[0-9]+/events")
#: The browser session cookie (deps.py reads it under this name too).
SESSION_COOKIE = "exotune_session"
_SESSION_COOKIE = SESSION_COOKIE.encode()


def default_capacity(pool_size: int, max_overflow: int) -> int:
    """Requests that may hold a database session at once: the pool less its reserve."""
    return max(1, pool_size + max_overflow - POOL_RESERVE)


class Places:
    """The process's places for requests that hold a database session (503 when none frees)."""

    def __init__(self, capacity: int, *, wait_s: float) -> None:
        self.capacity = capacity
        self.wait_s = wait_s
        self._free = asyncio.Semaphore(capacity)

    async def acquire(self) -> None:
        """Take a place, waiting up to ``wait_s``; ServerBusyError (503) when none frees."""
        try:
            await asyncio.wait_for(self._free.acquire(), timeout=self.wait_s)
        except TimeoutError:
            raise ServerBusyError(
                f"The server is busy: all {self.capacity} request places were taken for "
                f"{self.wait_s:g} s; retry after Retry-After seconds.",
                retry_after_s=RETRY_AFTER_S,
            ) from None

    def release(self) -> None:
        """Give a place back."""
        self._free.release()


class AdmissionMiddleware:
    """The per-caller cap of API requests (429 with ``Retry-After``)."""

    def __init__(self, app: ASGIApp, *, max_per_caller: int) -> None:
        self.app = app
        self.max_per_caller = max_per_caller
        self._by_caller: Counter[str] = Counter()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = str(scope.get("path", ""))
        if scope["type"] != "http" or not path.startswith(API_PREFIX + "/") or _is_stream(scope):
            await self.app(scope, receive, send)
            return
        # Device chunk uploads: ingestion's own limits (services/overload.py).
        caller = "" if path.startswith(_CHUNKS) else _caller(scope)
        if caller and self._by_caller[caller] >= self.max_per_caller:
            await _refuse(
                send,
                429,
                f"Too many requests at once from one caller: at most {self.max_per_caller} "
                "are handled at a time; retry after Retry-After seconds.",
            )
            return
        with self._counted(caller):
            await self.app(scope, receive, send)

    @contextmanager
    def _counted(self, caller: str) -> Iterator[None]:
        if not caller:  # not counted per caller
            yield
            return
        self._by_caller[caller] += 1
        try:
            yield
        finally:
            self._by_caller[caller] -= 1
            if self._by_caller[caller] <= 0:
                del self._by_caller[caller]


def _caller(scope: Scope) -> str:
    """Who is asking: a digest of the credential itself, else the client's address.

    The bearer token after its scheme (any case), or the value of the session cookie alone:
    another spelling of the scheme or another cookie beside it is the same caller.
    """
    for name, value in scope.get("headers", []):
        if name == b"authorization":
            scheme, _, token = value.partition(b" ")
            if scheme.lower() == b"bearer" and token.strip():
                return "t:" + hashlib.sha256(token.strip()).hexdigest()[:32]
        elif name == b"cookie":
            for part in value.split(b";"):
                key, _, cookie = part.strip().partition(b"=")
                if key == _SESSION_COOKIE and cookie:
                    return "s:" + hashlib.sha256(cookie).hexdigest()[:32]
    client = scope.get("client")
    return "a:" + (str(client[0]) if client else "unknown")


def _is_stream(scope: Scope) -> bool:
    """A device long-poll that waits, or a tuning job's server-sent events."""
    if scope["method"] != "GET":
        return False
    path = str(scope["path"])
    if _EVENTS.fullmatch(path):
        return True
    if path != _LONG_POLL or not any(n == b"if-none-match" for n, _ in scope.get("headers", [])):
        return False
    for part in bytes(scope.get("query_string", b"")).decode("latin-1").split("&"):
        name, _, value = part.partition("=")
        if name == "wait":
            try:
                return float(value) > 0
            except ValueError:
                return False
    return False


async def _refuse(send: Send, status: int, detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"retry-after", str(RETRY_AFTER_S).encode()),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})
