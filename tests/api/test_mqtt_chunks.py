"""Chunks over MQTT (issue 21): stored and acknowledged as ``PUT …/chunks/{seq}`` answers.

A real broker at 127.0.0.1:1883 (the ``broker`` fixture: skipped without one, required with
EXOTUNE_REQUIRE_MQTT=1), the app in-process on SQLite and PostgreSQL. Each test has its own
serials (the topics) and its own shared-subscription group, so the servers of parallel
workers on the one broker never take each other's chunks; a server that sees another's
chunk finds no such device and ignores it. The broker's ACL (who may publish on whose
topic) is tested against the deploy files in tests/device/test_mqtt_upload.py.
"""

from __future__ import annotations

import asyncio
import json
import logging
import queue
import threading
import uuid
from typing import Any

import paho.mqtt.client as mqtt
import pytest
from paho.mqtt.enums import CallbackAPIVersion
from paho.mqtt.packettypes import PacketTypes
from paho.mqtt.properties import Properties

from exotune.server.db.models import SampleChunkRow
from exotune.server.push.live import Subscription
from exotune.server.settings import Settings

from .conftest import MQTT_HOST, MQTT_PORT
from .factories import make_device, make_recording_trial, make_token, make_user
from .helpers import API, Api, bearer, serving
from .trialdata import binary_chunk

pytestmark = pytest.mark.anyio

BINARY = {"Content-Type": "application/octet-stream"}


class FakeDevice:
    """A device's MQTT side by hand: publishes chunks under its serial, collects its acks."""

    def __init__(self, serial: str) -> None:
        self.serial = serial
        self.acks: queue.Queue[dict[str, Any]] = queue.Queue()
        subscribed = threading.Event()
        self.client = mqtt.Client(CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
        self.client.on_message = lambda _c, _u, m: self.acks.put(json.loads(m.payload))
        self.client.on_subscribe = lambda *_args: subscribed.set()
        self.client.connect(MQTT_HOST, MQTT_PORT)
        self.client.subscribe(f"exotune/devices/{serial}/acks", qos=1)
        self.client.loop_start()
        assert subscribed.wait(5)

    def publish(
        self, trial_id: int, seq: int, body: bytes, *, content_type: str | None = None
    ) -> None:
        properties = None
        if content_type is not None:
            properties = Properties(PacketTypes.PUBLISH)
            properties.ContentType = content_type
        topic = f"exotune/devices/{self.serial}/chunks/{trial_id}/{seq}"
        self.client.publish(topic, body, qos=1, properties=properties).wait_for_publish(5)

    async def ack(self, timeout_s: float = 10) -> dict[str, Any]:
        return await asyncio.to_thread(self.acks.get, timeout=timeout_s)

    async def send(self, trial_id: int, seq: int, body: bytes, **kwargs: Any) -> dict[str, Any]:
        """Publish a chunk and wait for its acknowledgement."""
        self.publish(trial_id, seq, body, **kwargs)
        ack = await self.ack()
        assert (ack["trial_id"], ack["seq"]) == (trial_id, seq)
        return ack

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def unique_serial() -> str:
    return f"MC-{uuid.uuid4().hex[:10]}"


def chunk_body(n: int = 5, *, t0: float = 0.0, angle: float = 10.0) -> bytes:
    return binary_chunk(t0, 100.0, [angle + i for i in range(n)], [1.0] * n)


def _world(api: Api) -> tuple[Any, str, int, dict[str, str]]:
    """A device with a fresh serial, its recording trial, and an observer's headers."""
    with api.db() as s:
        device, _token = make_device(s, serial=unique_serial())
        user = make_user(s, role="observer")
        trial = make_recording_trial(s, device=device, user=user)
        return device.id, device.serial, trial.id, bearer(make_token(s, user))


def _rows(api: Api, trial_id: int) -> list[dict[str, Any]]:
    keep = ("seq", "t0_s", "sample_rate_hz", "n_samples", "columns", "payload", "content_hash")
    with api.db() as s:
        rows = s.query(SampleChunkRow).filter_by(trial_id=trial_id).order_by(SampleChunkRow.seq)
        return [{k: getattr(r, k) for k in keep} for r in rows]


async def test_a_chunk_over_mqtt_is_stored_as_a_put_stores_it(mqtt_api: Api) -> None:
    api = mqtt_api
    _device_id, serial, trial_id, _observer = _world(api)
    with api.db() as s:  # a second device and trial take the same chunk by PUT
        other, token = make_device(s, serial=unique_serial())
        put_trial = make_recording_trial(s, device=other, user=make_user(s)).id
    hub = api.app.state.live_hub
    device = FakeDevice(serial)
    with hub.subscribe(trial_id) as watched, hub.subscribe(put_trial) as watched_put:
        await _watch_both(api, device, trial_id, put_trial, token, watched, watched_put)


async def _announced(watched: Subscription) -> list[tuple[str, int]]:
    """The messages a watcher of the trial got so far: (type, seq)."""
    got = []
    while (message := await watched.next(timeout_s=0.3)) is not None:
        got.append((message["type"], message["seq"]))
    return got


async def _watch_both(
    api: Api,
    device: FakeDevice,
    trial_id: int,
    put_trial: int,
    token: str,
    watched: Subscription,
    watched_put: Subscription,
) -> None:
    try:
        ack = await device.send(trial_id, 0, chunk_body())
        assert ack["status"] == 201, ack
        # A new chunk goes to the trial's live watchers as a PUT's does (re-sends do not).
        assert await _announced(watched) == [("chunk", 0)]
        put = await api.client.put(
            f"{API}/device/trials/{put_trial}/chunks/0",
            content=chunk_body(),
            headers=bearer(token) | BINARY,
        )
        assert put.status_code == 201
        assert ack["content_hash"] == put.json()["content_hash"]
        assert _rows(api, trial_id) == _rows(api, put_trial)

        # QoS 1 is at least once; a device re-sends what was not acknowledged: both are 200.
        again = await device.send(trial_id, 0, chunk_body())
        assert (again["status"], again["content_hash"]) == (200, ack["content_hash"])
        # The JSON body of the PUT is taken too (named by the MQTT 5 content type, or not).
        as_json = {
            "t0": 0.05,
            "sample_rate_hz": 100.0,
            "thigh_angle_deg": [1.0, 2.0],
            "grf": [1.0, 1.0],
        }
        text = json.dumps(as_json).encode()
        assert (await device.send(trial_id, 1, text, content_type="application/json"))[
            "status"
        ] == 201
        assert (await device.send(trial_id, 1, text))["status"] == 200
        conflict = await device.send(trial_id, 0, chunk_body(angle=11.0))
        assert conflict["status"] == 409
        assert "different samples" in conflict["message"]
        assert [r["seq"] for r in _rows(api, trial_id)] == [0, 1]
        assert await _announced(watched) == [("chunk", 1)]
        assert await _announced(watched_put) == [("chunk", 0)]
    finally:
        device.close()


async def test_refusals_are_acknowledged_with_the_puts_status(mqtt_api: Api) -> None:
    api = mqtt_api
    _device_id, serial, trial_id, observer = _world(api)
    _other_id, other_serial, other_trial, _ = _world(api)
    device = FakeDevice(serial)
    try:
        # A trial of another device's session, published under the device's own serial.
        forbidden = await device.send(other_trial, 0, chunk_body())
        assert forbidden["status"] == 403, forbidden
        missing = await device.send(99_999, 0, chunk_body())
        assert missing["status"] == 404
        bad = await device.send(trial_id, 0, b"EXO1 is not a whole header")
        assert bad["status"] == 422
        assert bad["message"]
        unknown = await device.send(trial_id, 0, b"x", content_type="text/plain")
        assert unknown["status"] == 415
        assert (await device.send(trial_id, 0, chunk_body()))["status"] == 201
        stop = await api.client.post(f"{API}/trials/{trial_id}/stop", headers=observer)
        assert stop.status_code == 200
        late = await device.send(trial_id, 1, chunk_body(t0=0.05))
        assert late["status"] == 409
        assert "stopped" in late["message"]
        assert (await device.send(trial_id, 0, chunk_body()))["status"] == 200
        assert [r["seq"] for r in _rows(api, trial_id)] == [0]
        assert _rows(api, other_trial) == []
    finally:
        device.close()
    assert other_serial != serial


async def test_a_chunk_of_an_unknown_serial_is_ignored_and_logged(
    mqtt_api: Api, caplog: pytest.LogCaptureFixture
) -> None:
    api = mqtt_api
    _device_id, _serial, trial_id, _observer = _world(api)
    stranger = FakeDevice(unique_serial())
    try:
        with caplog.at_level(logging.WARNING, logger="exotune.server.push.mqtt_chunks"):
            stranger.publish(trial_id, 0, chunk_body())
            for _ in range(100):
                if any(stranger.serial in r.getMessage() for r in caplog.records):
                    break
                await asyncio.sleep(0.05)
        assert any("unknown device" in r.getMessage() for r in caplog.records)
        with pytest.raises(queue.Empty):
            await stranger.ack(timeout_s=0.5)  # not answered: there is nobody to answer
        assert _rows(api, trial_id) == []
    finally:
        stranger.close()


async def test_chunks_over_mqtt_are_off_unless_accepted(settings: Settings, broker: str) -> None:
    async with serving(settings.model_copy(update={"mqtt_url": broker})) as api:
        assert api.app.state.mqtt_chunks is None


def _stored_by(api: Api) -> float:
    """Chunks this app stored (its own metrics registry)."""
    registry = api.app.state.metrics.registry
    return registry.get_sample_value("exotune_ingested_chunks_total") or 0.0


async def test_two_api_processes_split_the_chunks_of_one_shared_subscription(
    settings: Settings, broker: str
) -> None:
    """Two apps on one database in one share group: each chunk is stored and answered once."""
    configured = settings.model_copy(
        update={
            "mqtt_url": broker,
            "mqtt_accept_chunks": True,
            "mqtt_share_group": f"test-{uuid.uuid4().hex[:12]}",
        }
    )
    async with serving(configured) as first, serving(configured) as second:
        for api in (first, second):
            ingest = api.app.state.mqtt_chunks
            assert await asyncio.to_thread(ingest.subscribed.wait, 10), "not subscribed"
        _device_id, serial, trial_id, _observer = _world(first)
        device = FakeDevice(serial)
        try:
            for seq in range(40):
                device.publish(trial_id, seq, chunk_body(t0=seq * 0.05))
            acks = [await device.ack() for _ in range(40)]
            with pytest.raises(queue.Empty):
                await device.ack(timeout_s=0.5)  # one answer per chunk, not one per process
        finally:
            device.close()
        assert sorted(a["seq"] for a in acks) == list(range(40))
        assert {a["status"] for a in acks} == {201}
        assert [r["seq"] for r in _rows(first, trial_id)] == list(range(40))
        assert min(_stored_by(first), _stored_by(second)) > 0  # both took some …
        assert _stored_by(first) + _stored_by(second) == 40  # … and none twice
