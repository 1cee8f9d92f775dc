"""The MQTT path against a real broker (127.0.0.1:1883): the retained desired state.

Required (not skipped) when EXOTUNE_REQUIRE_MQTT=1, as in tests/api/test_device_twin.py.
"""

from __future__ import annotations

import json
import os
import socket
import time
import uuid
from pathlib import Path

import paho.mqtt.client as mqtt
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from paho.mqtt.enums import CallbackAPIVersion

from exotune.core.types import ThresholdSet, Transition
from exotune.device.client import DeviceClient, DeviceConfig
from exotune.device.mqtt import desired_topic

from .helpers import make_document

BROKER = ("127.0.0.1", 1883)


@pytest.fixture
def broker() -> str:
    try:
        with socket.create_connection(BROKER, timeout=1):
            pass
    except OSError as exc:
        message = f"no MQTT broker at {BROKER[0]}:{BROKER[1]} ({exc})"
        if os.environ.get("EXOTUNE_REQUIRE_MQTT") == "1":
            pytest.fail(message + " and EXOTUNE_REQUIRE_MQTT=1")
        pytest.skip(message)
    return f"mqtt://{BROKER[0]}:{BROKER[1]}"


def _publish_retained(topic: str, payload: bytes) -> None:
    client = mqtt.Client(CallbackAPIVersion.VERSION2)
    client.connect(*BROKER)
    client.loop_start()
    try:
        client.publish(topic, payload, qos=1, retain=True).wait_for_publish(5)
    finally:
        client.disconnect()
        client.loop_stop()


def test_a_device_applies_a_pushed_document_with_the_rest_server_down(
    broker: str, signing_key: Ed25519PrivateKey, tmp_path: Path
) -> None:
    serial = f"MQ-DEV-{uuid.uuid4().hex[:8]}"  # retained messages outlive the test
    thresholds = ThresholdSet.default("ewalk").with_values({Transition.W_SD: 8.5})
    desired = {
        "threshold_set": make_document(signing_key, thresholds=thresholds, serial=serial),
        "session_id": 1,
        # unsigned: whoever can publish on the broker could write it, so it is ignored
        "active_trial": {"id": 77, "session_id": 1, "number": 1},
        "etag": '"x"',
    }
    _publish_retained(desired_topic(serial), json.dumps(desired).encode())
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        closed = probe.getsockname()[1]
    events: list[str] = []
    client = DeviceClient(
        DeviceConfig(
            server_url=f"http://127.0.0.1:{closed}",  # REST is down: only MQTT delivers
            token="t",
            serial=serial,
            exo_model="ewalk",
            state_dir=tmp_path,
            server_key=signing_key.public_key(),
            mqtt_url=broker,
        ),
        sample_rate_hz=100.0,
        grf_reference=700.0,
        on_event=events.append,
    )
    try:
        with client:
            deadline = time.monotonic() + 10
            while client.applier.applied is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert client.applier.applied is not None, events
            assert client.applier.thresholds[Transition.W_SD] == 8.5
            assert any("via mqtt" in e for e in events), events
            assert client.status().mqtt_problem is None
            assert client.status().desired_trial_id is None  # only the long-poll sets it
    finally:
        _publish_retained(desired_topic(serial), b"")  # clear the retained message
