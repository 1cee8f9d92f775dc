"""The live trial socket: hello, chunks from ingestion, label and stop events, refusals; LiveHub."""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from starlette.testclient import TestClient, WebSocketTestSession
from starlette.websockets import WebSocketDisconnect

from exotune.server.api import live as live_api
from exotune.server.app import create_app
from exotune.server.db.engine import transaction
from exotune.server.push.live import LiveHub, LiveOverflowError
from exotune.server.settings import Settings

from .factories import (
    PASSWORD,
    make_device,
    make_recording_trial,
    make_token,
    make_user,
)
from .helpers import API, bearer

ORIGIN = {"Origin": "http://testserver"}  # TestClient's own origin


@dataclass
class Live:
    """A running app (lifespan entered) with a logged-in browser and a device."""

    client: TestClient
    trial_id: int
    device: dict[str, str]  # the device's Authorization header
    user: dict[str, str]  # a bearer header of the same observer (REST calls)
    csrf: str


def _setup(client: TestClient) -> Live:
    app = client.app
    with transaction(app.state.sessions) as s:  # type: ignore[attr-defined]
        user = make_user(s, role="observer")
        device, device_token = make_device(s)
        trial = make_recording_trial(s, device=device, user=user)
        trial_id, email, user_token = trial.id, user.email, make_token(s, user)
    login = client.post(f"{API}/auth/login", json={"email": email, "password": PASSWORD})
    assert login.status_code == 200, login.text
    return Live(
        client, trial_id, bearer(device_token), bearer(user_token), login.json()["csrf_token"]
    )


@pytest.fixture
def live(settings: Settings) -> Iterator[Live]:
    """The app for this test's database, served by Starlette's TestClient."""
    app = create_app(settings, migrate=True)
    with TestClient(app) as client:
        yield _setup(client)


def _chunk(n: int = 4, *, t0: float = 1_765_000_000.0, angle: float = 10.0) -> dict[str, Any]:
    return {
        "t0": t0,
        "sample_rate_hz": 100.0,
        "thigh_angle_deg": [angle + i / 4 for i in range(n)],
        "grf": [0.5] * n,
        "fsm_mode": ["walk", None, "sit", "stair_descent"][:n],
    }


def _pings_until_closed(ws: WebSocketTestSession) -> None:
    while True:
        assert ws.receive_json()["type"] == "ping"


def _close_code(live: Live, path: str, **headers: str) -> tuple[int, str]:
    with pytest.raises(WebSocketDisconnect) as raised:
        with live.client.websocket_connect(path, headers=headers) as ws:
            ws.receive_json()
    return raised.value.code, raised.value.reason


def test_hello_then_a_new_chunk_arrives_and_a_resend_does_not(live: Live) -> None:
    url = f"{API}/device/trials/{live.trial_id}/chunks"
    with live.client.websocket_connect(f"{API}/trials/{live.trial_id}/live", headers=ORIGIN) as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello"
        assert isinstance(hello["server_time_s"], float)
        trial = live.client.get(f"{API}/trials/{live.trial_id}", headers=live.user).json()
        assert hello["trial"] == trial
        assert hello["trial"]["status"] == "recording"

        stored = live.client.put(f"{url}/0", json=_chunk(), headers=live.device)
        assert stored.status_code == 201, stored.text
        message = ws.receive_json()
        assert message == {
            "type": "chunk",
            "trial_id": live.trial_id,
            "seq": 0,
            "t0_s": 1_765_000_000.0,
            "sample_rate_hz": 100.0,
            "n_samples": 4,
            "thigh_angle_deg": [10.0, 10.25, 10.5, 10.75],
            "grf": [0.5, 0.5, 0.5, 0.5],
            "fsm_mode": ["walk", None, "sit", "stair_descent"],
        }

        again = live.client.put(f"{url}/0", json=_chunk(), headers=live.device)
        assert again.status_code == 200
        plain = {k: v for k, v in _chunk(t0=1_765_000_000.04).items() if k != "fsm_mode"}
        assert live.client.put(f"{url}/1", json=plain, headers=live.device).status_code == 201
        following = ws.receive_json()  # the re-send of seq 0 published nothing
        assert (following["type"], following["seq"], following["fsm_mode"]) == ("chunk", 1, None)


def test_label_created_updated_deleted_and_trial_stopped(live: Live) -> None:
    write = {"X-CSRF-Token": live.csrf}  # the browser's cookie session, as the page sends it
    with live.client.websocket_connect(f"{API}/trials/{live.trial_id}/live") as ws:
        assert ws.receive_json()["type"] == "hello"
        body = {"t_s": 12.5, "mode": "sit", "client_id": "c-1", "latency_correction_s": 0.25}
        created = live.client.post(f"{API}/trials/{live.trial_id}/labels", json=body, headers=write)
        assert created.status_code == 201, created.text
        message = ws.receive_json()
        assert message == {"type": "label", "action": "created", "label": created.json()}
        assert message["label"]["corrected_t_s"] == 12.25

        retry = live.client.post(f"{API}/trials/{live.trial_id}/labels", json=body, headers=write)
        assert retry.status_code == 200  # a retry is not news

        label_id = created.json()["id"]
        patched = live.client.patch(
            f"{API}/labels/{label_id}", json={"mode": "walk"}, headers=write
        )
        assert patched.status_code == 200
        message = ws.receive_json()
        assert message == {"type": "label", "action": "updated", "label": patched.json()}

        assert live.client.delete(f"{API}/labels/{label_id}", headers=write).status_code == 204
        message = ws.receive_json()
        assert (message["type"], message["action"]) == ("label", "deleted")
        assert message["label"]["id"] == label_id
        assert message["label"]["deleted_at"] is not None

        stopped = live.client.post(f"{API}/trials/{live.trial_id}/stop", headers=write)
        assert stopped.status_code == 200
        message = ws.receive_json()
        assert message == {"type": "trial", "trial": stopped.json()}
        assert message["trial"]["status"] == "stopped"


def test_a_bearer_token_works_pings_come_and_a_logout_ends_it(
    live: Live, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(live_api, "PING_S", 0.05)
    live.client.cookies.clear()
    path = f"{API}/trials/{live.trial_id}/live"
    with live.client.websocket_connect(path, headers=live.user) as ws:
        assert ws.receive_json()["type"] == "hello"
        ping = ws.receive_json()
        assert ping["type"] == "ping"
        assert isinstance(ping["server_time_s"], float)
        assert ws.receive_json()["type"] == "ping"
        logout = live.client.post(f"{API}/auth/logout", headers=live.user)
        assert logout.status_code == 204
        with pytest.raises(WebSocketDisconnect) as raised:  # checked again before each ping
            _pings_until_closed(ws)
        assert raised.value.code == 4401
        assert "logged out" in raised.value.reason


def test_refusals_4401_4404_4403(live: Live) -> None:
    path = f"{API}/trials/{live.trial_id}/live"
    assert _close_code(live, f"{API}/trials/999999/live")[0] == 4404
    code, reason = _close_code(live, path, Origin="http://evil.example")
    assert code == 4403
    assert reason
    assert _close_code(live, path, Origin="https://testserver.evil.example")[0] == 4403
    with live.client.websocket_connect(path, headers={"Origin": "https://testserver"}) as ws:
        assert ws.receive_json()["type"] == "hello"  # the https origin of this host is its own
    live.client.cookies.clear()
    code, reason = _close_code(live, path)
    assert code == 4401
    assert "Log in" in reason
    assert _close_code(live, path, Authorization="Bearer not-a-token")[0] == 4401
    live.client.cookies.set("exotune_session", "forged", path=API)
    assert _close_code(live, path)[0] == 4401


def test_a_client_that_falls_behind_is_closed_with_1013(settings: Settings) -> None:
    app = create_app(settings, migrate=True)
    app.state.live_hub = LiveHub(queue_size=2)
    with TestClient(app) as client:
        setup = _setup(client)
        hub: LiveHub = app.state.live_hub
        with client.websocket_connect(f"{API}/trials/{setup.trial_id}/live") as ws:
            assert ws.receive_json()["type"] == "hello"

            def burst() -> None:  # on the loop: delivered before the socket's task runs again
                for i in range(5):
                    hub.publish(setup.trial_id, {"type": "ping", "server_time_s": float(i)})

            assert client.portal is not None
            client.portal.call(burst)
            with pytest.raises(WebSocketDisconnect) as raised:  # the backlog was dropped
                ws.receive_json()
            assert raised.value.code == 1013
        assert hub.subscribers(setup.trial_id) == 0


@pytest.mark.anyio
async def test_hub_fans_out_across_threads_and_overflows() -> None:
    hub = LiveHub(queue_size=3)
    hub.publish(1, {"n": 0})  # not started: nothing happens
    hub.start(asyncio.get_running_loop())
    hub.publish(1, {"n": 0})  # nobody watches: nothing happens
    assert not hub.wants(1)  # so ingestion builds no message
    with hub.subscribe(1) as first, hub.subscribe(1) as second, hub.subscribe(2) as other:
        assert hub.subscribers(1) == 2
        assert hub.wants(1)
        assert hub.wants(2)
        assert not hub.wants(3)
        thread = threading.Thread(target=hub.publish, args=(1, {"n": 1}))
        thread.start()
        thread.join()
        assert await first.next(timeout_s=1) == {"n": 1}
        assert await second.next(timeout_s=1) == {"n": 1}
        assert await other.next(timeout_s=0.01) is None  # another trial's message
        for n in range(4):
            hub.publish(1, {"n": n})
        await asyncio.sleep(0.01)
        with pytest.raises(LiveOverflowError):
            await first.next(timeout_s=1)
        assert first.overflowed
        assert second.overflowed
        assert hub.subscribers(1) == 0
        hub.publish(1, {"n": 9})  # no-op once everyone overflowed
    assert hub.subscribers(2) == 0
    assert not hub.wants(2)
    hub.attach(_NoRelay())  # another process's page may watch any trial
    assert hub.wants(3)
    hub.stop()
    assert not hub.wants(3)


class _NoRelay:
    """A relay that sends nowhere (what ``LiveHub.wants`` asks is only whether one is attached)."""

    def publish(self, channel: str, payload: str) -> None:
        pass


def test_sockets_get_an_access_line_and_metrics(
    live: Live, caplog: pytest.LogCaptureFixture
) -> None:
    path = f"{API}/trials/{live.trial_id}/live"
    route = f"{API}/trials/{{trial_id}}/live"
    with caplog.at_level(logging.INFO, logger="exotune.access"):
        with live.client.websocket_connect(path, headers=ORIGIN) as ws:
            assert ws.receive_json()["type"] == "hello"
            scraped = live.client.get("/metrics").text
            assert f'exotune_websockets_open{{route="{route}"}} 1.0' in scraped
        assert _close_code(live, path, Origin="http://evil.example")[0] == 4403
    scraped = live.client.get("/metrics").text
    assert f'exotune_websockets_open{{route="{route}"}} 0.0' in scraped
    assert f'exotune_websocket_sessions_total{{code="1000",route="{route}"}} 1.0' in scraped
    assert f'exotune_websocket_sessions_total{{code="4403",route="{route}"}} 1.0' in scraped
    lines = [r.getMessage() for r in caplog.records if r.name == "exotune.access"]
    assert any(line.startswith(f"WEBSOCKET {route} closed 1000 after ") for line in lines)
    assert any(f"WEBSOCKET {route} " in line and " 4403 " in line for line in lines)
