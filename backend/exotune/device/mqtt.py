"""The optional MQTT path: the retained ``exotune/devices/<serial>/desired`` message.

paho-mqtt 2.x with ``CallbackAPIVersion.VERSION2``; its network loop runs in its own
thread and reconnects by itself (1 s doubling to 30 s). A message is handled exactly like
a twin answer (the document in it is verified the same way); MQTT only saves latency.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any
from urllib.parse import urlsplit


def desired_topic(serial: str) -> str:
    """The retained topic the server publishes a device's desired state on."""
    return f"exotune/devices/{serial}/desired"


class MqttDesired:
    """Subscribes to the device's desired topic and passes each message on."""

    def __init__(
        self,
        url: str,
        *,
        serial: str,
        on_desired: Callable[[dict[str, Any], str], object],
        on_status: Callable[[str | None], object],
    ) -> None:
        parts = urlsplit(url)
        if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
            # not echoed: the URL may carry the broker password
            raise ValueError(
                "--mqtt must look like mqtt://[user:password@]host:1883 or mqtts://host"
            )
        import paho.mqtt.client as paho
        from paho.mqtt.enums import CallbackAPIVersion

        self.host = parts.hostname
        self.port = parts.port or (8883 if parts.scheme == "mqtts" else 1883)
        self.topic = desired_topic(serial)
        self.on_desired = on_desired
        self.on_status = on_status
        client = paho.Client(CallbackAPIVersion.VERSION2, client_id=f"exotune-device-{serial}")
        if parts.username:
            client.username_pw_set(parts.username, parts.password)
        if parts.scheme == "mqtts":
            client.tls_set()
        client.reconnect_delay_set(min_delay=1, max_delay=30)
        client.on_connect = self._on_connect
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        self._client = client

    def start(self) -> None:
        """Connect in the background (a broker that is down is retried)."""
        self._client.connect_async(self.host, self.port, keepalive=30)
        self._client.loop_start()

    def stop(self) -> None:
        """Disconnect and stop the network thread."""
        self._client.disconnect()
        self._client.loop_stop()

    def _on_connect(
        self, client: Any, _userdata: Any, _flags: Any, reason_code: Any, _properties: Any
    ) -> None:
        if reason_code.is_failure:
            self.on_status(f"MQTT broker refused the connection ({reason_code})")
            return
        client.subscribe(self.topic, qos=1)
        self.on_status(None)

    def _on_disconnect(
        self, _client: Any, _userdata: Any, _flags: Any, reason_code: Any, _properties: Any
    ) -> None:
        self.on_status(f"MQTT disconnected ({reason_code}); reconnecting")

    def _on_message(self, _client: Any, _userdata: Any, message: Any) -> None:
        if not message.payload:  # a cleared retained message
            return
        try:
            desired = json.loads(message.payload)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            self.on_status(f"MQTT message on {message.topic} is not JSON ({exc})")
            return
        if isinstance(desired, dict):
            self.on_desired(desired, "mqtt")
