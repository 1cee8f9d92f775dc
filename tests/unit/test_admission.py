"""The admission of API requests (exotune.server.admission), on an app that holds each request.

A request to the inner app waits until the test releases it, so the places and the per-caller
counts are known exactly when the next request arrives.
"""

from __future__ import annotations

import asyncio
import json
from typing import Any

import pytest

from exotune.server.admission import AdmissionMiddleware, default_capacity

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


def _scope(path: str, *, token: str | None = None, query: bytes = b"", method: str = "GET") -> Any:
    headers = [(b"authorization", f"Bearer {token}".encode())] if token else []
    return {
        "type": "http",
        "method": method,
        "path": path,
        "query_string": query,
        "headers": headers,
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
    app = AdmissionMiddleware(inner, max_concurrent=10, max_per_caller=3, wait_s=5)
    held = [
        asyncio.create_task(_call(app, _scope("/api/v1/subjects", token="a"))) for _ in range(3)
    ]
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


async def test_the_process_admits_its_capacity_and_refuses_after_the_wait() -> None:
    inner = HeldApp()
    app = AdmissionMiddleware(inner, max_concurrent=2, max_per_caller=10, wait_s=0.05)
    held = [asyncio.create_task(_call(app, _scope("/api/v1/x", token=t))) for t in "ab"]
    await _settle()
    status, headers, body = await _call(app, _scope("/api/v1/x", token="c"))
    assert (status, headers[b"retry-after"]) == (503, b"1")
    assert "all 2 request places were taken for 0.05 s" in body["detail"]
    assert inner.running == 2
    waiting = asyncio.create_task(_call(app, _scope("/api/v1/x", token="d")))
    await _settle()
    inner.release.set()  # a place frees in time for the waiting request
    assert [s for s, _, _ in await asyncio.gather(*held, waiting)] == [200, 200, 200]


async def test_streams_and_non_api_paths_take_no_place_and_no_share() -> None:
    inner = HeldApp()
    app = AdmissionMiddleware(inner, max_concurrent=1, max_per_caller=1, wait_s=0.05)
    poll = _scope("/api/v1/device/state", token="dev", query=b"wait=30")
    events = _scope("/api/v1/tuning-jobs/3/events", token="dev")
    streams = (poll, _scope("/healthz"), poll, events, events)
    tasks = [asyncio.create_task(_call(app, s)) for s in streams]
    await _settle()
    assert inner.running == 5
    # the one place is still free for a normal request
    normal = asyncio.create_task(_call(app, _scope("/api/v1/device/state", token="dev")))
    await _settle()
    assert inner.running == 6
    inner.release.set()
    assert [s for s, _, _ in await asyncio.gather(*tasks, normal)] == [200] * 6


async def test_without_a_credential_the_address_is_the_caller() -> None:
    inner = HeldApp()
    app = AdmissionMiddleware(inner, max_concurrent=10, max_per_caller=1, wait_s=5)
    first = asyncio.create_task(_call(app, _scope("/api/v1/auth/token", method="POST")))
    await _settle()
    assert (await _call(app, _scope("/api/v1/auth/token", method="POST")))[0] == 429
    inner.release.set()
    assert (await first)[0] == 200


def test_the_default_capacity_leaves_the_pool_a_reserve() -> None:
    assert default_capacity(5, 15) == 18
    assert default_capacity(1, 0) == 1


async def test_device_chunk_uploads_are_left_to_ingestions_own_limits() -> None:
    inner = HeldApp()
    app = AdmissionMiddleware(inner, max_concurrent=10, max_per_caller=1, wait_s=5)
    put = _scope("/api/v1/device/trials/4/chunks/7", token="dev", method="PUT")
    tasks = [asyncio.create_task(_call(app, put)) for _ in range(3)]
    await _settle()
    assert inner.running == 3  # the per-caller share does not apply, the process places do
    inner.release.set()
    assert [s for s, _, _ in await asyncio.gather(*tasks)] == [200] * 3
