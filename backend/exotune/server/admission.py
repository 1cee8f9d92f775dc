"""Admission of API requests: never more at once than the connection pool can serve.

Why (issue 17 #4): a request takes its pooled database connection in its first dependency
(the login check) and keeps it until it ends, while it waits for a worker thread for its
endpoint. With 40 threads and 15-20 connections, 100-200 concurrent requests left every
connection held by requests waiting for a thread, and every thread waiting for a connection:
nothing was answered until the pool timeout (200 concurrent observer requests: 0 answers in
90 s). Two limits, in the event loop, before any thread or connection is taken:

- **per caller** (a bearer token, a session cookie or, without either, the client address):
  at most ``api_max_inflight_per_caller`` requests at once; more get 429 with
  ``Retry-After`` at once, so one caller cannot fill the process. Device chunk uploads are
  not counted per caller: ingestion has its own limits per device and per process
  (``services/overload.py``: a chunk rate per device, 16 uploads in hand per process);
- **per process**: at most ``api_max_concurrent`` requests hold a database session at once
  (default: the pool's size + overflow, less two for the work that runs beside requests: job
  progress, twin checks); a request waits up to ``api_admission_wait_s`` for a place, then
  gets 503 with ``Retry-After``.

A place is held from the request's start to its last byte. Not counted at all (they last
long and hold no connection or thread while they wait; each re-reads the database briefly on a
thread of its own): a device long-poll that waits (``GET /device/state?wait=N``, at most two
per device anyway) and a tuning job's server-sent events (``GET …/events``, whose database
session ends before the stream starts); nor anything outside ``/api/`` (health, metrics, the
dashboard's files). WebSockets are not HTTP requests here. The counters live in the
process: behind a proxy each process applies them to what it receives.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager

from starlette.types import ASGIApp, Receive, Scope, Send

from .api import API_PREFIX

#: Connections left for what runs beside requests (job progress, twin re-checks, readyz).
POOL_RESERVE = 2
RETRY_AFTER_S = 1
_LONG_POLL = f"{API_PREFIX}/device/state"
_CHUNKS = f"{API_PREFIX}/device/trials/"


def default_capacity(pool_size: int, max_overflow: int) -> int:
    """Requests that may hold a database session at once: the pool less its reserve."""
    return max(1, pool_size + max_overflow - POOL_RESERVE)


class AdmissionMiddleware:
    """The per-caller cap (429) and the process's admission of API requests (503)."""

    def __init__(
        self, app: ASGIApp, *, max_concurrent: int, max_per_caller: int, wait_s: float
    ) -> None:
        self.app = app
        self.max_concurrent = max_concurrent
        self.max_per_caller = max_per_caller
        self.wait_s = wait_s
        self._places = asyncio.Semaphore(max_concurrent)
        self._by_caller: Counter[str] = Counter()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or not str(scope["path"]).startswith(API_PREFIX + "/"):
            await self.app(scope, receive, send)
            return
        if _is_stream(scope):  # holds no connection or thread while it waits
            await self.app(scope, receive, send)
            return
        caller = _caller(scope)
        if str(scope["path"]).startswith(_CHUNKS):  # ingestion's own limits (services/overload)
            caller = ""
        if caller and self._by_caller[caller] >= self.max_per_caller:
            await _refuse(
                send,
                429,
                f"Too many requests at once from one caller: at most {self.max_per_caller} "
                "are handled at a time; retry after Retry-After seconds.",
            )
            return
        with self._counted(caller):
            try:
                await asyncio.wait_for(self._places.acquire(), timeout=self.wait_s)
            except TimeoutError:
                await _refuse(
                    send,
                    503,
                    f"The server is busy: all {self.max_concurrent} request places were taken "
                    f"for {self.wait_s:g} s; retry after Retry-After seconds.",
                )
                return
            try:
                await self.app(scope, receive, send)
            finally:
                self._places.release()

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
    """Who is asking: a digest of the credential sent, else the client's address."""
    credential = b""
    for name, value in scope.get("headers", []):
        if name == b"authorization" and value[:7].lower() == b"bearer ":
            credential = value
            break
        if name == b"cookie" and b"exotune_session=" in value:
            credential = value
    if credential:
        return "c:" + hashlib.sha256(credential).hexdigest()[:32]
    client = scope.get("client")
    return "a:" + (str(client[0]) if client else "unknown")


def _is_stream(scope: Scope) -> bool:
    """A device long-poll that waits, or a job's server-sent events: long, and idle inside."""
    if scope["method"] != "GET":
        return False
    path = str(scope["path"])
    if path.endswith("/events"):
        return True
    if path != _LONG_POLL:
        return False
    query = bytes(scope.get("query_string", b"")).decode("latin-1")
    return any(part.startswith("wait=") and part != "wait=0" for part in query.split("&") if part)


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
