"""The admission of API requests (exotune.server.admission), on an app that holds each request.

A request to the inner app waits until the test releases it, so the per-caller counts and the
process's places are known exactly when the next request arrives.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import pytest

from exotune.server.admission import AdmissionMiddleware, Places, default_capacity
from exotune.server.services.overload import ServerBusyError

pytestmark = pytest.mark.anyio


@pytest.fixture
def anyio_backend() -> str:
    return "asyncio"


class HeldApp:
    """An ASGI app that answers 200 once ``release`` is set; counts what it is running."""

    def __init__(self) -> None:
        self.release = asyncio.Event()
        self.running = 0

    async def __call__(self, _scope: Any, _receive: Any, send: Any) -> None:
        self.running += 1
        try:
            await self.release.wait()
        finally:
            self.running -= 1
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"{}"})


def _scope(
    path: str,
    *,
    token: str | None = None,
    query: bytes = b"",
    method: str = "GET",
    headers: list[tuple[bytes, bytes]] | None = None,
) -> Any:
    sent = [(b"authorization", f"Bearer {token}".encode())] if token else []
    return {
        "type": "http",
        "method": method,
        "path": path,
        "query_string": query,
        "headers": sent + (headers or []),
        "client": ("192.0.2.1", 5000),
    }


async def _call(app: Any, scope: Any) -> tuple[int, dict[bytes, bytes], Any]:
    sent: list[Any] = []

    async def receive() -> Any:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: Any) -> None:
        sent.append(message)

    await app(scope, receive, send)
    start, body = sent
    headers = dict(start["headers"])
    return start["status"], headers, json.loads(body["body"] or b"null")


async def _settle() -> None:
    for _ in range(5):
        await asyncio.sleep(0)


async def test_one_caller_gets_429_beyond_its_share_at_once() -> None:
    inner = HeldApp()
    app = AdmissionMiddleware(inner, max_per_caller=3)
    subjects = _scope("/api/v1/subjects", token="a")
    held = [asyncio.create_task(_call(app, subjects)) for _ in range(3)]
    await _settle()
    status, headers, body = await _call(app, _scope("/api/v1/subjects", token="a"))
    assert (status, headers[b"retry-after"]) == (429, b"1")
    assert "at most 3 are handled at a time" in body["detail"]
    other = asyncio.create_task(_call(app, _scope("/api/v1/subjects", token="b")))
    await _settle()
    assert inner.running == 4  # another caller is not refused
    inner.release.set()
    assert [s for s, _, _ in await asyncio.gather(*held, other)] == [200] * 4
    assert (await _call(app, _scope("/api/v1/subjects", token="a")))[0] == 200  # counts freed


async def test_another_spelling_of_the_same_credential_is_the_same_caller() -> None:
    """Found in review: the scheme's case and an extra cookie made a new caller."""
    inner = HeldApp()
    app = AdmissionMiddleware(inner, max_per_caller=1)
    first = asyncio.create_task(_call(app, _scope("/api/v1/x", token="tok")))
    await _settle()
    spellings = [
        _scope("/api/v1/x", headers=[(b"authorization", b"BEARER tok")]),
        _scope("/api/v1/x", headers=[(b"authorization", b"bearer   tok")]),
    ]
    assert [(await _call(app, s))[0] for s in spellings] == [429, 429]
    cookie = _scope("/api/v1/x", headers=[(b"cookie", b"exotune_session=abc")])
    held = asyncio.create_task(_call(app, cookie))
    await _settle()
    other_cookies = _scope("/api/v1/x", headers=[(b"cookie", b"junk=1; exotune_session=abc")])
    assert (await _call(app, other_cookies))[0] == 429
    inner.release.set()
    assert [s for s, _, _ in await asyncio.gather(first, held)] == [200, 200]


async def test_the_process_places_admit_their_capacity_and_refuse_after_the_wait() -> None:
    places = Places(2, wait_s=0.05)
    await places.acquire()
    await places.acquire()
    with pytest.raises(ServerBusyError, match="all 2 request places were taken for 0.05 s"):
        await places.acquire()
    waiting = asyncio.create_task(places.acquire())
    await _settle()
    places.release()  # a place frees in time for the waiting request
    await asyncio.wait_for(waiting, 1)
    busy = ServerBusyError("x")
    assert (busy.status_code, busy.headers) == (503, {"Retry-After": "1"})


async def test_streams_and_non_api_paths_are_not_counted_per_caller() -> None:
    inner = HeldApp()
    app = AdmissionMiddleware(inner, max_per_caller=1)
    waiting_poll = [(b"if-none-match", b'"x"')]
    poll = _scope("/api/v1/device/state", token="dev", query=b"wait=30", headers=waiting_poll)
    events = _scope("/api/v1/tuning-jobs/3/events", token="dev")
    streams = (poll, _scope("/healthz"), poll, events, events)
    tasks = [asyncio.create_task(_call(app, s)) for s in streams]
    await _settle()
    assert inner.running == 5
    normal = asyncio.create_task(_call(app, _scope("/api/v1/device/state", token="dev")))
    await _settle()
    assert inner.running == 6  # the caller's one share is still free for a normal request
    # Not streams, so counted: wait=0 or a wait without If-None-Match (answered at once),
    # and any other path ending in /events.
    for fake in (
        _scope("/api/v1/device/state", token="dev", query=b"wait=0.0", headers=waiting_poll),
        _scope("/api/v1/device/state", token="dev", query=b"wait=5"),
        _scope("/api/v1/subjects/3/events", token="dev"),
    ):
        assert (await _call(app, fake))[0] == 429
    inner.release.set()
    assert [s for s, _, _ in await asyncio.gather(*tasks, normal)] == [200] * 6


async def test_without_a_credential_the_address_is_the_caller() -> None:
    inner = HeldApp()
    app = AdmissionMiddleware(inner, max_per_caller=1)
    first = asyncio.create_task(_call(app, _scope("/api/v1/auth/token", method="POST")))
    await _settle()
    assert (await _call(app, _scope("/api/v1/auth/token", method="POST")))[0] == 429
    inner.release.set()
    assert (await first)[0] == 200


async def test_device_chunk_uploads_are_left_to_ingestions_own_limits() -> None:
    inner = HeldApp()
    app = AdmissionMiddleware(inner, max_per_caller=1)
    put = _scope("/api/v1/device/trials/4/chunks/7", token="dev", method="PUT")
    tasks = [asyncio.create_task(_call(app, put)) for _ in range(3)]
    await _settle()
    assert inner.running == 3
    inner.release.set()
    assert [s for s, _, _ in await asyncio.gather(*tasks)] == [200] * 3


def test_the_default_capacity_leaves_the_pool_a_reserve() -> None:
    assert default_capacity(5, 15) == 18
    assert default_capacity(1, 0) == 1
