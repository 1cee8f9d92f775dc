"""Chunk ingestion over MQTT (optional; docs/device-channel.md, "Uploading chunks over MQTT").

With ``EXOTUNE_MQTT_URL`` and ``EXOTUNE_MQTT_ACCEPT_CHUNKS``, the server takes the chunks
devices publish (QoS 1) on ``exotune/devices/<serial>/chunks/<trial_id>/<seq>``: the body of
``PUT /device/trials/{trial_id}/chunks/{seq}`` (the binary EXO1 layout or the JSON body; the
MQTT 5 content type says which, else the first bytes do), with the binary body's
``thresholds_in_force`` as the user property of that name. The broker authenticates the
device and its ACL lets only user ``<serial>`` write those topics (deploy/mosquitto/), so the
serial in the topic is the device; the server maps it to the device's id (cached) and
stores the chunk with the same rules as the PUT, by the same code
(``api.ingest.receive_device_chunk``: the rate, the parse, ``ChunkWriter.store``, the live
hub and the shadow). After the commit it publishes, QoS 1, on ``exotune/devices/<serial>/acks``
``{"trial_id", "seq", "status", "message"?, "retry_after_s"?, "content_hash"?}`` with the
status the PUT would have answered. A chunk of an unknown serial is logged and not answered.

The subscription is shared (``$share/<EXOTUNE_MQTT_SHARE_GROUP>/…``, default ``exotune``):
each chunk goes to one of the API processes subscribed. paho's network thread only queues;
``WORKERS`` threads do the database work, so concurrent chunks reach the writer together
and SQLite's group commit batches them. With ``MAX_PENDING`` chunks waiting, a new one is
answered 503 at once. Delivery is at least once end to end: a device re-sends what is not
acknowledged (device/mqtt_uploader.py), and a re-send is answered 200 by the content hash.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import queue
import socket
import threading
import time
import uuid
from dataclasses import dataclass
from typing import Any

import paho.mqtt.client as mqtt
from paho.mqtt.properties import Properties
from paho.mqtt.reasoncodes import ReasonCode
from sqlalchemy import Engine, select
from starlette.datastructures import State

from ..api.ingest import BINARY_TYPE, JSON_TYPE, Ingestion, receive_device_chunk
from ..db.models import DeviceRow
from ..errors import AppError
from ..services.chunks import BINARY_MAGIC
from ..settings import Settings
from .mqtt import BrokerAddress

log = logging.getLogger(__name__)

CHUNK_TOPICS = "exotune/devices/+/chunks/#"
ACK_TOPIC = "exotune/devices/{serial}/acks"
IN_FORCE_PROPERTY = "thresholds_in_force"
WORKERS = 4
MAX_PENDING = 2_000
MAX_INFLIGHT_ACKS = 1_000
MAX_QUEUED_ACKS = 10_000
#: How long an unknown serial is not looked up again (a flood of them must not load the database).
UNKNOWN_SERIAL_S = 10.0


@dataclass(frozen=True, slots=True)
class ChunkMessage:
    """One chunk as it came from the broker."""

    serial: str
    trial_id: int
    seq: int
    media_type: str
    body: bytes
    in_force: str | None


def parse_topic(topic: str) -> tuple[str, int, int] | None:
    """(serial, trial id, seq) of ``exotune/devices/<serial>/chunks/<trial_id>/<seq>``, or None."""
    parts = topic.split("/")
    if len(parts) != 6 or parts[:2] != ["exotune", "devices"] or parts[3] != "chunks":
        return None
    trial, seq = parts[4], parts[5]
    if not (trial.isdigit() and seq.isdigit() and len(trial) < 11 and len(seq) < 11):
        return None  # the PUT's path ints: 0 .. 2³¹ - 1
    if int(trial) > 2**31 - 1 or int(seq) > 2**31 - 1:
        return None
    return parts[2], int(trial), int(seq)


def media_type_of(body: bytes, properties: Properties | None) -> str:
    """The MQTT 5 content type, else binary when the body starts with the EXO1 magic."""
    given = getattr(properties, "ContentType", None)
    if isinstance(given, str) and given:
        return given.split(";")[0].strip().lower()
    return BINARY_TYPE if body.startswith(BINARY_MAGIC) else JSON_TYPE


def in_force_of(properties: Properties | None) -> str | None:
    """The ``thresholds_in_force`` user property (the binary body's header over HTTP)."""
    for name, value in getattr(properties, "UserProperty", None) or ():
        if name == IN_FORCE_PROPERTY:
            return str(value)
    return None


def no_delay(client: mqtt.Client) -> None:
    """Turn Nagle's algorithm off on the client's socket (paho leaves it on).

    An acknowledgement is a small packet answering a small packet: with Nagle on both ends
    and the peer's delayed ACK, each waited ~40 ms (measured: p50 96 ms per chunk on
    loopback, docs/benchmarks.md). The broker needs ``set_tcp_nodelay true`` too
    (deploy/mosquitto/mosquitto.conf).
    """
    sock = client.socket()
    if isinstance(sock, socket.socket):
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)


def ack_payload(chunk: ChunkMessage, status: int, **extra: Any) -> bytes:
    """The acknowledgement's JSON: trial, seq and the PUT's status (plus message, retry)."""
    body = {"trial_id": chunk.trial_id, "seq": chunk.seq, "status": status}
    body |= {key: value for key, value in extra.items() if value is not None}
    return json.dumps(body, separators=(",", ":")).encode("utf-8")


class MqttChunkIngest:
    """Stores the chunks devices publish and acknowledges each (a shared subscription)."""

    def __init__(
        self, url: str, *, state: State, share_group: str = "exotune", workers: int = WORKERS
    ) -> None:
        self.address = BrokerAddress.parse(url)
        self.subscription = f"$share/{share_group}/{CHUNK_TOPICS}"
        #: Set while the shared subscription is in place (for readiness and tests).
        self.subscribed = threading.Event()
        self.state = state
        self.ingestion = Ingestion.of_app(state)
        self.engine: Engine = state.engine
        self._pending: queue.Queue[ChunkMessage | None] = queue.Queue(maxsize=MAX_PENDING)
        self._device_ids: dict[str, int] = {}
        self._unknown: dict[str, float] = {}  # serial → when it was found unknown
        self._workers = [
            threading.Thread(target=self._run, name=f"exotune-mqtt-chunks-{i}", daemon=True)
            for i in range(workers)
        ]
        # Unique per client: two with one id take the session from each other (two apps in
        # one process, or containers with one host name and pid 1). The session is clean, and
        # a device re-sends what a process took but did not acknowledge.
        client_id = f"exotune-ingest-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.client = self.address.new_client(client_id, protocol=mqtt.MQTTv5)
        # Acknowledgements go out QoS 1: paho's defaults (20 in flight, the rest queued up to
        # MAX_QUEUED_MESSAGES, then dropped) lost acknowledgements with 10 devices × 32
        # chunks in flight, and the devices re-sent after their timeout.
        self.client.max_inflight_messages_set(MAX_INFLIGHT_ACKS)
        self.client.max_queued_messages_set(MAX_QUEUED_ACKS)
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = self._on_disconnect
        self.client.on_message = self._on_message
        self.client.on_subscribe = lambda *_args: self.subscribed.set()

    def start(self) -> None:
        """Start the workers and connect in the background (paho retries until it answers)."""
        for worker in self._workers:
            worker.start()
        self.client.connect_async(self.address.host, self.address.port, keepalive=30)
        self.client.loop_start()

    def stop(self) -> None:
        """Unsubscribe, finish the chunks in hand, disconnect."""
        if self.client.is_connected():
            self.client.unsubscribe(self.subscription)
        for _ in self._workers:
            self._pending.put(None)
        for worker in self._workers:
            worker.join(timeout=10)
        self.client.disconnect()
        self.client.loop_stop()

    # paho callbacks: the network thread; they only queue

    def _on_connect(
        self,
        client: mqtt.Client,
        _userdata: Any,
        _flags: mqtt.ConnectFlags,
        reason_code: ReasonCode,
        _properties: Properties | None,
    ) -> None:
        if reason_code.is_failure:
            log.warning(
                "MQTT broker %s refused the ingest connection: %s", self.address, reason_code
            )
            return
        no_delay(client)
        client.subscribe(self.subscription, qos=1)
        log.info("taking device chunks from the MQTT broker %s", self.address)

    def _on_disconnect(
        self,
        _client: mqtt.Client,
        _userdata: Any,
        _flags: mqtt.DisconnectFlags,
        reason_code: ReasonCode,
        _properties: Properties | None,
    ) -> None:
        self.subscribed.clear()
        if reason_code.is_failure:
            log.warning("lost the MQTT broker %s (%s); reconnecting", self.address, reason_code)

    def _on_message(self, _client: mqtt.Client, _userdata: Any, message: mqtt.MQTTMessage) -> None:
        where = parse_topic(message.topic)
        if where is None:
            log.warning("MQTT message on %r ignored: not a chunk topic", message.topic)
            return
        serial, trial_id, seq = where
        body = bytes(message.payload)
        properties = getattr(message, "properties", None)
        chunk = ChunkMessage(
            serial, trial_id, seq, media_type_of(body, properties), body, in_force_of(properties)
        )
        try:
            self._pending.put_nowait(chunk)
        except queue.Full:  # answered at once, as the PUT's in-flight limit does
            self._ack(chunk, 503, message="The server is busy; re-send later.", retry_after_s=1)

    # the workers: database work and acknowledgements

    def _run(self) -> None:
        while True:
            chunk = self._pending.get()
            if chunk is None:
                return
            try:
                self._receive(chunk)
            except Exception:  # a worker must survive anything one chunk does
                log.exception("MQTT chunk %s of trial %s failed", chunk.seq, chunk.trial_id)
                with contextlib.suppress(Exception):  # the device re-sends it unanswered too
                    self._ack(chunk, 500, message="The server failed to store the chunk.")

    def _receive(self, chunk: ChunkMessage) -> None:
        device_id = self._device_id(chunk.serial)
        if device_id is None:
            log.warning(
                "MQTT chunk on the topic of unknown device %r ignored (trial %s, seq %s)",
                chunk.serial,
                chunk.trial_id,
                chunk.seq,
            )
            return
        try:
            stored, created = receive_device_chunk(
                self.ingestion,
                device_id=device_id,
                trial_id=chunk.trial_id,
                seq=chunk.seq,
                media_type=chunk.media_type,
                body=chunk.body,
                live_hub=getattr(self.state, "live_hub", None),
                in_force=chunk.in_force,
                shadow=getattr(self.state, "shadow", None),
            )
        except AppError as exc:
            retry = (exc.headers or {}).get("Retry-After")
            self._ack(
                chunk,
                exc.status_code,
                message=exc.message,
                retry_after_s=int(retry) if retry and retry.isdigit() else None,
            )
            return
        if created:
            self.state.metrics.chunk_stored(stored.n_samples)
        self._ack(chunk, 201 if created else 200, content_hash=stored.content_hash)

    def _device_id(self, serial: str) -> int | None:
        """The id of the device with this serial (cached; None: no such device)."""
        found = self._device_ids.get(serial)
        if found is not None:
            return found
        if time.monotonic() - self._unknown.get(serial, -UNKNOWN_SERIAL_S) < UNKNOWN_SERIAL_S:
            return None
        with self.engine.connect() as conn:
            device_id = conn.scalar(select(DeviceRow.id).where(DeviceRow.serial == serial))
        if device_id is None:
            self._unknown[serial] = time.monotonic()
            return None
        self._device_ids[serial] = int(device_id)
        return int(device_id)

    def _ack(self, chunk: ChunkMessage, status: int, **extra: Any) -> None:
        payload = ack_payload(chunk, status, **extra)
        self.client.publish(ACK_TOPIC.format(serial=chunk.serial), payload, qos=1)


def start(settings: Settings, state: State) -> MqttChunkIngest | None:
    """The MQTT chunk ingestion of an app, started; None unless configured."""
    if settings.mqtt_url is None or not settings.mqtt_accept_chunks:
        return None
    ingest = MqttChunkIngest(settings.mqtt_url, state=state, share_group=settings.mqtt_share_group)
    ingest.start()
    return ingest
