"""Sends the spool over MQTT: each chunk deleted only on the server's acknowledgement.

The MQTT twin of :mod:`.uploader` (``exotune device run --transport mqtt``; docs/device-channel.md,
"Uploading chunks over MQTT"). A chunk is published QoS 1 on
``exotune/devices/<serial>/chunks/<trial_id>/<seq>`` with its spooled body (the binary EXO1
layout, named by the MQTT 5 content type; the set in force as the ``thresholds_in_force``
user property), and stays in the spool until the server's acknowledgement on
``exotune/devices/<serial>/acks`` says what the PUT would have answered. The broker's
PUBACK only says the broker has it, not that it is stored, so it deletes nothing.

Up to ``window`` chunks are in flight at once, oldest first. The outcome of an
acknowledgement is the uploader's table (:mod:`.uploader`): 201/200 delete the chunk; 403,
404, 409, 413, 415 and 422 dead-letter it; 429, 503 and 507 wait ``retry_after_s`` (plus up to
20 % jitter); anything else backs off (0.5 s doubling to 30 s). A chunk without an
acknowledgement after ``ack_timeout_s`` is sent again, and so is every chunk in flight when the
connection to the broker comes back (acknowledgements published meanwhile are lost to a
clean session): the server answers a re-send 200 by its content hash, so nothing is stored
twice. With the broker down the spool just grows; paho reconnects (1 s doubling to 30 s).
"""

from __future__ import annotations

import json
import logging
import queue
import random
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import unquote, urlsplit

from .spool import Spool, SpooledChunk
from .uploader import (
    DEAD_STATUSES,
    RETRY_AFTER_STATUSES,
    Attempt,
    Outcome,
    UploadStats,
    backoff_s,
    record,
)

log = logging.getLogger(__name__)
WINDOW = 32
ACK_TIMEOUT_S = 10.0
#: With room in the window, how often the spool is looked at for new chunks (a 0.1 s chunk
#: waits at most this long before it is published).
POLL_S = 0.01
IN_FORCE_PROPERTY = "thresholds_in_force"


def chunk_topic(serial: str, trial_id: int, seq: int) -> str:
    """The topic a device publishes one chunk on."""
    return f"exotune/devices/{serial}/chunks/{trial_id}/{seq}"


def ack_topic(serial: str) -> str:
    """The topic the server acknowledges a device's chunks on."""
    return f"exotune/devices/{serial}/acks"


def retry_wait_s(base_s: float, rng: random.Random) -> float:
    """The server's ``retry_after_s`` plus 0–20 % jitter (as :func:`.uploader.retry_after_s`)."""
    base = max(base_s, 0.0)
    return base + rng.uniform(0.0, 0.2 * max(base, 0.5))


@dataclass(slots=True)
class _InFlight:
    chunk: SpooledChunk
    sent_at: float


class MqttUploader:
    """Drains a spool over MQTT (an :class:`.uploader.Uploader` with the same spool rules)."""

    def __init__(
        self,
        url: str,
        *,
        serial: str,
        spool: Spool,
        rng: random.Random | None = None,
        on_attempt: Callable[[Attempt], object] | None = None,
        window: int = WINDOW,
        ack_timeout_s: float = ACK_TIMEOUT_S,
    ) -> None:
        parts = urlsplit(url)
        if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
            # not echoed: the URL may carry the broker password
            raise ValueError("the MQTT URL must look like mqtt://[user:password@]host:1883")
        import paho.mqtt.client as paho
        from paho.mqtt.enums import CallbackAPIVersion

        self.serial = serial
        self.spool = spool
        self.rng = rng or random.Random()
        self.on_attempt = on_attempt
        self.window = window
        self.ack_timeout_s = ack_timeout_s
        self.stats = UploadStats()
        self.host = parts.hostname
        self.port = parts.port or (8883 if parts.scheme == "mqtts" else 1883)
        self._stop = threading.Event()
        self._ready = threading.Event()  # connected and subscribed to the acknowledgements
        self._connections = 0  # bumped by each subscription: what was in flight is sent again
        self._acks: queue.Queue[dict[str, Any]] = queue.Queue()
        self._in_flight: dict[tuple[int, int], _InFlight] = {}
        self._hold_until = 0.0
        self._failures = 0
        client = paho.Client(
            CallbackAPIVersion.VERSION2,
            client_id=f"exotune-device-{serial}-chunks",
            protocol=paho.MQTTv5,
        )
        if parts.username:
            client.username_pw_set(unquote(parts.username), unquote(parts.password or ""))
        if parts.scheme == "mqtts":
            client.tls_set()
        client.reconnect_delay_set(min_delay=1, max_delay=30)
        client.on_connect = self._on_connect
        client.on_subscribe = self._on_subscribe
        client.on_disconnect = self._on_disconnect
        client.on_message = self._on_message
        self._client = client

    # ----- the network thread: it only records ------------------------------------------

    def _on_connect(
        self, client: Any, _userdata: Any, _flags: Any, reason_code: Any, _properties: Any
    ) -> None:
        if reason_code.is_failure:
            self.stats.last_error = f"MQTT broker refused the connection ({reason_code})"
            return
        sock = client.socket()  # Nagle off: a small chunk is sent at once (as the server's)
        if isinstance(sock, socket.socket):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        client.subscribe(ack_topic(self.serial), qos=1)

    def _on_subscribe(self, *_args: Any) -> None:
        self._connections += 1
        self._ready.set()

    def _on_disconnect(
        self, _client: Any, _userdata: Any, _flags: Any, reason_code: Any, _properties: Any
    ) -> None:
        self._ready.clear()
        if not self._stop.is_set():
            self.stats.last_error = f"MQTT disconnected ({reason_code}); reconnecting"

    def _on_message(self, _client: Any, _userdata: Any, message: Any) -> None:
        try:
            ack = json.loads(message.payload)
        except (UnicodeDecodeError, json.JSONDecodeError):
            log.warning("acknowledgement on %s is not JSON; ignored", message.topic)
            return
        if isinstance(ack, dict):
            self._acks.put(ack)

    # ----- the upload thread ------------------------------------------------------------

    def stop(self) -> None:
        """Ask ``run`` to return and disconnect (what is not acknowledged stays spooled)."""
        self._stop.set()

    def run(self, *, idle_wait_s: float = 0.2) -> None:
        """Connect, then send and collect acknowledgements until ``stop()``."""
        self._client.connect_async(self.host, self.port, keepalive=30)
        self._client.loop_start()
        try:
            seen_connections = 0
            while not self._stop.is_set():
                if not self._ready.wait(idle_wait_s):
                    continue  # the broker is away: the spool keeps the chunks
                if self._connections != seen_connections:
                    seen_connections = self._connections
                    self._in_flight.clear()  # their acknowledgements may be lost: send again
                try:
                    self.step(wait_s=idle_wait_s)
                except Exception as exc:  # a spool error must not end the uploads
                    self._failures += 1
                    self.stats.last_error = f"uploader error: {type(exc).__name__}: {exc}"
                    log.exception("uploading over MQTT failed; retrying")
                    self._stop.wait(backoff_s(self._failures, self.rng))
        finally:
            self._client.disconnect()
            self._client.loop_stop()

    def step(self, *, wait_s: float) -> None:
        """Publish what the window allows, then handle the acknowledgements that came."""
        now = time.monotonic()
        self._expire(now)
        if now < self._hold_until:  # the server asked to wait, or a backoff
            timeout = min(wait_s, self._hold_until - now)
        elif len(self._in_flight) < self.window:
            self._publish_oldest(now)
            timeout = POLL_S  # room in the window: look for new chunks again soon
        else:
            timeout = wait_s
        try:
            ack = self._acks.get(timeout=timeout)
        except queue.Empty:
            return
        self._handle(ack)
        while True:
            try:
                self._handle(self._acks.get_nowait())
            except queue.Empty:
                return

    def _publish_oldest(self, now: float) -> None:
        from paho.mqtt.packettypes import PacketTypes
        from paho.mqtt.properties import Properties

        in_flight_ids = {sent.chunk.id for sent in self._in_flight.values()}
        for chunk in self.spool.oldest_chunks(self.window):
            if len(self._in_flight) >= self.window:
                return
            if chunk.id in in_flight_ids:
                continue
            properties = Properties(PacketTypes.PUBLISH)  # type: ignore[no-untyped-call]
            properties.ContentType = chunk.content_type
            if chunk.in_force is not None:
                properties.UserProperty = (IN_FORCE_PROPERTY, chunk.in_force)
            topic = chunk_topic(self.serial, chunk.trial_id, chunk.seq)
            self._client.publish(topic, chunk.body, qos=1, properties=properties)
            self._in_flight[(chunk.trial_id, chunk.seq)] = _InFlight(chunk, now)

    def _expire(self, now: float) -> None:
        """Chunks without an acknowledgement for ``ack_timeout_s``: back off, send again."""
        late = [k for k, s in self._in_flight.items() if now - s.sent_at > self.ack_timeout_s]
        for key in late:
            sent = self._in_flight.pop(key)
            message = f"no acknowledgement within {self.ack_timeout_s:g} s"
            self.spool.record_failure(sent.chunk.id, message)
            wait_s = self._back_off()
            self._count(Attempt(sent.chunk, Outcome.BACKOFF, None, message, wait_s))

    def _handle(self, ack: dict[str, Any]) -> None:
        """Act on one acknowledgement as the uploader acts on the PUT's answer."""
        key = (ack.get("trial_id"), ack.get("seq"))
        sent = self._in_flight.pop(key, None)  # type: ignore[arg-type]
        status = ack.get("status")
        if sent is None or not isinstance(status, int):
            return  # a late answer to a chunk sent again meanwhile (or acknowledged already)
        chunk, detail = sent.chunk, str(ack.get("message") or "")
        if status in (200, 201):
            self.spool.acknowledge(chunk.id)
            self._failures = 0
            self._count(Attempt(chunk, Outcome.ACKNOWLEDGED, status, ""))
        elif status in DEAD_STATUSES:
            self.spool.dead_letter(chunk, status=status, detail=detail)
            self._count(Attempt(chunk, Outcome.DEAD, status, detail))
        elif status in RETRY_AFTER_STATUSES:
            self.spool.record_failure(chunk.id, f"{status}: {detail}")
            given = ack.get("retry_after_s")
            wait_s = retry_wait_s(float(given) if isinstance(given, int | float) else 1.0, self.rng)
            self._hold(wait_s)
            self._count(Attempt(chunk, Outcome.RETRY_AFTER, status, detail, wait_s))
        else:
            self.spool.record_failure(chunk.id, f"{status}: {detail}")
            wait_s = self._back_off()
            self._count(Attempt(chunk, Outcome.BACKOFF, status, detail, wait_s))

    def _hold(self, wait_s: float) -> None:
        self._hold_until = max(self._hold_until, time.monotonic() + wait_s)

    def _back_off(self) -> float:
        """Hold sending for the next backoff; the wait grows once per hold, not per chunk.

        A window of chunks fails together (the server away: every one times out): counted
        per chunk, 32 failures would jump to the 30 s ceiling at the first outage.
        """
        now = time.monotonic()
        if now >= self._hold_until:
            self._failures += 1
            self._hold(backoff_s(self._failures, self.rng))
        return max(self._hold_until - now, 0.0)

    def _count(self, attempt: Attempt) -> None:
        record(self.stats, attempt)
        if self.on_attempt is not None:
            self.on_attempt(attempt)
