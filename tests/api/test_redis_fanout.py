"""Fan-out across API processes over Redis pub/sub (``EXOTUNE_REDIS_URL``).

Two real ``exotune serve`` processes share one SQLite file and one Redis: a live socket on
B hears a chunk and a label stored through A, and a device long-polling B gets the set
approved on A before its long-poll ends. Then the bridge itself, two of them in this
process: each message reaches the other process once and its own subscribers once (no
echo), and the subscription comes back after Redis drops the connection (CLIENT KILL),
with the subscribers that may have missed messages told to refetch.

Redis is required (not skipped) when EXOTUNE_REQUIRE_REDIS=1, which .ci/run sets.
"""

from __future__ import annotations

import asyncio
import json
import random
import threading
import time
from collections.abc import AsyncIterator
from contextlib import ExitStack, asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis
from websockets.sync.client import connect

from exotune.server.db.engine import make_engine, session_factory, transaction
from exotune.server.db.migrate import upgrade
from exotune.server.db.models import VisitSessionRow
from exotune.server.push.channels import LIVE_CHANNEL, TWIN_CHANNEL
from exotune.server.push.hub import TwinHub
from exotune.server.push.live import RELAY_LOST, LiveHub, LiveOverflowError
from exotune.server.push.redis_bridge import RedisBridge
from exotune.server.settings import Settings

from .factories import PASSWORD, make_device, make_recording_trial, make_token, make_user
from .helpers import API, acknowledging, bearer, serving
from .test_live_server import _env, _free_port, running_server

WAIT_S = 10.0  # generous bound on any one delivery (never a latency assertion)


# -- two server processes ---------------------------------------------------------------


def _receive(ws: Any, kind: str) -> dict[str, Any]:
    """The next message of type ``kind`` (pings skipped)."""
    deadline = time.monotonic() + WAIT_S
    while True:
        message: dict[str, Any] = json.loads(ws.recv(timeout=deadline - time.monotonic()))
        if message["type"] != "ping":
            assert message["type"] == kind, message
            return message


def _chunk(n: int = 4) -> dict[str, Any]:
    return {
        "t0": 1_765_000_000.0,
        "sample_rate_hz": 100.0,
        "thigh_angle_deg": [10.0 + i / 4 for i in range(n)],
        "grf": [0.5] * n,
    }


def test_two_processes_share_live_events_and_twin_wake_ups(tmp_path: Path, redis_url: str) -> None:
    settings = Settings(data_dir=tmp_path / "data")
    engine = make_engine(settings)
    upgrade(engine)  # once, before two processes open the same file
    with transaction(session_factory(engine)) as s:
        clinician = make_user(s, role="clinician")
        device, device_token = make_device(s)
        trial = make_recording_trial(s, device=device, user=clinician)
        user = bearer(make_token(s, clinician))
        visit = s.get(VisitSessionRow, trial.session_id)
        assert visit is not None
        ids = {"trial": trial.id, "subject": visit.subject_id}
    engine.dispose()
    device_auth = bearer(device_token)

    env_a, env_b = (_env(settings, _free_port()) for _ in range(2))
    with ExitStack() as stack:
        a, _ = stack.enter_context(running_server(env_a | {"EXOTUNE_REDIS_URL": redis_url}))
        b, _ = stack.enter_context(running_server(env_b | {"EXOTUNE_REDIS_URL": redis_url}))
        assert b.get("/readyz").json()["status"] == "ok"

        url = f"ws://127.0.0.1:{env_b['EXOTUNE_PORT']}{API}/trials/{ids['trial']}/live"
        with connect(url, additional_headers=user) as ws:
            assert _receive(ws, "hello")["trial"]["id"] == ids["trial"]
            stored = a.put(
                f"{API}/device/trials/{ids['trial']}/chunks/0", json=_chunk(), headers=device_auth
            )
            assert stored.status_code == 201, stored.text
            chunk = _receive(ws, "chunk")
            assert (chunk["seq"], chunk["n_samples"]) == (0, 4)
            body = {"t_s": 12.5, "mode": "sit", "client_id": "c-1", "latency_correction_s": 0.25}
            label = a.post(f"{API}/trials/{ids['trial']}/labels", json=body, headers=user)
            assert label.status_code == 201, label.text
            assert _receive(ws, "label") == {
                "type": "label",
                "action": "created",
                "label": label.json(),
            }

        held = b.get(f"{API}/device/state", headers=device_auth)
        assert held.status_code == 200, held.text
        proposed = a.post(
            f"{API}/subjects/{ids['subject']}/threshold-sets",
            json={"thresholds": {"W-SD": 8.0}},
            headers=user,
        )
        assert proposed.status_code == 201, proposed.text
        poll_s = 30
        answer: list[httpx.Response] = []
        poll = threading.Thread(
            target=lambda: answer.append(
                b.get(
                    f"{API}/device/state",
                    params={"wait": poll_s},
                    headers=device_auth | {"If-None-Match": held.headers["ETag"]},
                    timeout=poll_s + 30,
                )
            )
        )
        poll.start()
        time.sleep(0.3)  # the long-poll is waiting on B
        listed = a.get(f"{API}/subjects/{ids['subject']}/threshold-sets", headers=user)
        approved_at = time.monotonic()
        approved = a.post(
            f"{API}/threshold-sets/{proposed.json()['id']}/approve",
            json={"password": PASSWORD, "meaning": "approved for use"}
            | acknowledging(proposed.json()),
            headers=user | {"If-Match": listed.headers["ETag"]},
        )
        assert approved.status_code == 200, approved.text
        poll.join(timeout=poll_s + 30)
        woke_after_s = time.monotonic() - approved_at
        (woken,) = answer
        assert woken.status_code == 200, woken.text  # a new state, not the 304 of the timeout
        assert woken.json()["desired"]["threshold_set"]["version"] == 1
        assert woke_after_s < poll_s  # well before the long-poll's own end
        print(f"long-poll on B woke {woke_after_s:.3f} s after the approval on A")  # noqa: T201


@pytest.mark.anyio
async def test_without_redis_the_server_serves_in_process_and_is_not_ready(
    tmp_path: Path,
) -> None:
    dead = f"redis://127.0.0.1:{_free_port()}/0"  # nothing listens there
    async with serving(Settings(data_dir=tmp_path / "data", redis_url=dead)) as api:
        ready = await api.client.get("/readyz")
        assert ready.status_code == 503
        assert ready.json()["detail"] == f"Redis at {dead} is unreachable (ConnectionError)."
        assert (await api.client.get("/healthz")).status_code == 200
        hub: LiveHub = api.app.state.live_hub
        with hub.subscribe(7) as subscription:  # in-process delivery goes on
            await asyncio.to_thread(hub.publish, 7, {"type": "test"})
            assert await subscription.next(timeout_s=WAIT_S) == {"type": "test"}


# -- the bridge, two "processes" in this one ----------------------------------------------


@asynccontextmanager
async def _process(url: str) -> AsyncIterator[tuple[RedisBridge, LiveHub, TwinHub]]:
    """A bridge with a live hub and a twin hub, wired as the app's lifespan wires them."""
    loop = asyncio.get_running_loop()
    live, twin, bridge = LiveHub(), TwinHub(), RedisBridge(url, backoff_max_s=1.0)
    live.start(loop)
    twin.start(loop)
    live.attach(bridge)
    twin.attach(bridge)
    bridge.on(LIVE_CHANNEL, live.receive)
    bridge.on(TWIN_CHANNEL, twin.receive)
    bridge.on_restored(live.relay_restored)
    await bridge.start()
    try:
        await _until(lambda: bridge.connected)
        yield bridge, live, twin
    finally:
        await bridge.stop()
        live.stop()
        twin.stop()


async def _until(condition: Any) -> None:
    async with asyncio.timeout(WAIT_S):
        while not condition():
            await asyncio.sleep(0.02)


@pytest.mark.anyio
async def test_each_message_reaches_every_process_once(redis_url: str) -> None:
    trial_id, device_id = random.randrange(10**9, 2 * 10**9), random.randrange(10**9, 2 * 10**9)
    async with (
        _process(redis_url) as (_, live_a, twin_a),
        _process(redis_url) as (_, live_b, twin_b),
    ):
        with live_a.subscribe(trial_id) as at_a, live_b.subscribe(trial_id) as at_b:
            for k in (1, 2):
                await asyncio.to_thread(live_a.publish, trial_id, {"type": "test", "k": k})
            assert [await at_b.next(timeout_s=WAIT_S) for _ in range(2)] == [
                {"type": "test", "k": 1},
                {"type": "test", "k": 2},
            ]
            live_b.publish(trial_id, {"type": "test", "k": 3})
            # Redis keeps a channel's order: A's own echoes of 1 and 2 (if any) would come
            # before 3, so A must see exactly 1, 2 (local), 3 (from B).
            assert [(await at_a.next(timeout_s=WAIT_S) or {}).get("k") for _ in range(3)] == [
                1,
                2,
                3,
            ]
            assert await at_a.next(timeout_s=0.2) is None
            assert await at_b.next(timeout_s=0.2) == {"type": "test", "k": 3}  # its own, once

        seen_b = twin_b.version(device_id)
        twin_a.notify([device_id])
        await twin_b.wait(device_id, seen=seen_b, timeout_s=WAIT_S)
        assert twin_b.version(device_id) == seen_b + 1
        twin_b.notify([device_id + 1])  # after A's echo, if there were one
        await _until(lambda: twin_a.version(device_id + 1) == 1)
        assert twin_a.version(device_id) == 1  # its own notification, once


@pytest.mark.anyio
async def test_the_bridge_comes_back_after_redis_drops_it(redis_url: str) -> None:
    trial_id = random.randrange(10**9, 2 * 10**9)
    admin = redis.asyncio.Redis.from_url(redis_url)
    try:
        async with (
            _process(redis_url) as (bridge_a, live_a, _),
            _process(redis_url) as (
                _,
                live_b,
                _,
            ),
        ):
            with live_a.subscribe(trial_id) as before:
                killed = await admin.client_kill_filter(_id=await _subscriber_id(admin, bridge_a))
                assert killed == 1
                await _until(lambda: not bridge_a.connected)
                await _until(lambda: bridge_a.connected)
                # A's subscribers may have missed messages meanwhile: they must refetch.
                with pytest.raises(LiveOverflowError) as lost:
                    await before.next(timeout_s=WAIT_S)
                assert lost.value.reason == RELAY_LOST  # the socket's close reason
            with live_a.subscribe(trial_id) as after:
                live_b.publish(trial_id, {"type": "test", "k": 1})
                assert await after.next(timeout_s=WAIT_S) == {"type": "test", "k": 1}
    finally:
        await admin.aclose()


async def _subscriber_id(admin: Any, bridge: RedisBridge) -> str:
    """The Redis client id of the bridge's subscription (named after its origin)."""
    for client in await admin.client_list():
        if client.get("name") == f"exotune-bridge-{bridge.origin}":
            return str(client["id"])
    raise AssertionError("the bridge's subscription is not connected")
