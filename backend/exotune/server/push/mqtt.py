"""MQTT push of desired device state (optional; docs/device-channel.md, "MQTT").

With ``EXOTUNE_MQTT_URL`` set, each change of a device's desired state is published
**retained, QoS 1** on ``exotune/devices/<serial>/desired`` (the twin's ``desired`` plus
``etag``), and reports published by devices on ``exotune/devices/<serial>/reported`` are
stored like ``POST /device/state/reported``: the broker's ACL lets only the device whose
user name is ``<serial>`` write that topic (deploy/mosquitto/).

Threads: paho's network thread (``loop_start``) only moves bytes and queues work; one
worker thread does the database work and the publishing, so neither the event loop nor
the network thread waits for the database. What is published comes from the database
(``services.twin``), never from the notification, and a device is republished only when
its ETag differs from the last one this process published. The worker publishes every
device when the connection is (re-)established (the retained state is refreshed after a
broker restart) and re-checks every device every ``RESYNC_S`` seconds, which catches
changes made by other processes. A broker that is down is logged; the server keeps
serving and devices follow the twin by long-polling.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import socket
import threading
import uuid
from dataclasses import dataclass
from typing import Any
from urllib.parse import unquote, urlsplit

import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion, MQTTProtocolVersion
from paho.mqtt.properties import Properties
from paho.mqtt.reasoncodes import ReasonCode
from pydantic import ValidationError
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from ..db.engine import transaction
from ..db.models import DeviceRow
from ..schemas.twin import ReportIn
from ..services import reported_state, twin
from ..services.signing import SigningKey

log = logging.getLogger(__name__)

DESIRED_TOPIC = "exotune/devices/{serial}/desired"
REPORTED_TOPICS = "exotune/devices/+/reported"
#: Work items (reports, publish requests) waiting for the worker before reports are dropped.
MAX_PENDING_WORK = 10_000
RESYNC_S = 5.0
MAX_QUEUED_MESSAGES = 1000


@dataclass(frozen=True)
class BrokerAddress:
    """Where the broker is and how to log in (from ``mqtt[s]://[user:pass@]host[:port]``)."""

    host: str
    port: int
    username: str | None
    password: str | None
    tls: bool

    @classmethod
    def parse(cls, url: str) -> BrokerAddress:
        """Parse an ``mqtt://`` or ``mqtts://`` URL (ValueError if it is neither)."""
        parts = urlsplit(url)
        if parts.scheme not in ("mqtt", "mqtts") or not parts.hostname:
            raise ValueError("an MQTT URL looks like mqtt://[user:password@]host[:port]")
        tls = parts.scheme == "mqtts"
        return cls(
            host=parts.hostname,
            port=parts.port or (8883 if tls else 1883),
            username=unquote(parts.username) if parts.username else None,
            password=unquote(parts.password) if parts.password else None,
            tls=tls,
        )

    def new_client(
        self, client_id: str, *, protocol: MQTTProtocolVersion = mqtt.MQTTv311
    ) -> mqtt.Client:
        """A paho client for this broker: its login, TLS for mqtts, reconnecting 1–30 s apart."""
        client = mqtt.Client(CallbackAPIVersion.VERSION2, client_id=client_id, protocol=protocol)
        if self.username is not None:
            client.username_pw_set(self.username, self.password)
        if self.tls:
            client.tls_set()
        client.reconnect_delay_set(min_delay=1, max_delay=30)
        return client

    def __str__(self) -> str:  # never the password
        return f"{'mqtts' if self.tls else 'mqtt'}://{self.host}:{self.port}"


def desired_payload(desired: twin.Desired) -> bytes:
    """The retained message: the twin's ``desired`` plus its ``etag``."""
    body = desired.body | {"etag": desired.etag}
    return json.dumps(body, separators=(",", ":"), allow_nan=False).encode("utf-8")


_ALL = None  # a work item naming every device


@dataclass(frozen=True)
class _Publish:
    device_ids: frozenset[int] | None  # None: every device
    force: bool = False


@dataclass(frozen=True)
class _Report:
    serial: str
    payload: bytes


_Work = _Publish | _Report | None  # None stops the worker


class MqttPublisher:
    """Publishes desired device state to an MQTT broker and stores reports from it."""

    def __init__(
        self,
        url: str,
        *,
        sessions: sessionmaker[Session],
        key: SigningKey,
        resync_s: float = RESYNC_S,
        accept_reports: bool = False,
    ) -> None:
        self.address = BrokerAddress.parse(url)
        self.accept_reports = accept_reports
        self.sessions = sessions
        self.key = key
        self.resync_s = resync_s
        self._work: queue.Queue[_Work] = queue.Queue(maxsize=MAX_PENDING_WORK)
        self._published: dict[int, str] = {}  # device id → ETag last published (worker only)
        self._worker = threading.Thread(target=self._run, name="exotune-mqtt", daemon=True)
        # Unique per publisher: two with one id (two apps in a process, or containers whose
        # host name and pid agree) would have the broker drop each in turn, forever.
        client_id = f"exotune-server-{socket.gethostname()}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        self.client = self.address.new_client(client_id)
        self.client.max_queued_messages_set(MAX_QUEUED_MESSAGES)
        self.client.on_connect = self._on_connect
        self.client.on_connect_fail = self._on_connect_fail
        self.client.on_disconnect = self._on_disconnect
        self.client.on_message = self._on_message

    def start(self) -> None:
        """Connect in the background (paho retries until the broker answers)."""
        self._worker.start()
        self.client.connect_async(self.address.host, self.address.port, keepalive=30)
        self.client.loop_start()

    def stop(self) -> None:
        """Finish the queued work, disconnect and stop both threads."""
        self._work.put(None)
        self._worker.join(timeout=10)
        self.client.disconnect()
        self.client.loop_stop()

    def notify(self, device_ids: frozenset[int]) -> None:
        """Republish these devices (a TwinHub listener: called after a commit, any thread)."""
        self._work.put(_Publish(device_ids))

    # paho callbacks: the network thread; they only queue work

    def _on_connect(
        self,
        client: mqtt.Client,
        _userdata: Any,
        _flags: mqtt.ConnectFlags,
        reason_code: ReasonCode,
        _properties: Properties | None,
    ) -> None:
        if reason_code.is_failure:
            log.warning("MQTT broker %s refused the connection: %s", self.address, reason_code)
            return
        log.info("connected to the MQTT broker %s", self.address)
        if self.accept_reports:
            client.subscribe(REPORTED_TOPICS, qos=1)
        self._work.put(_Publish(_ALL, force=True))

    def _on_connect_fail(self, _client: mqtt.Client, _userdata: Any) -> None:
        log.warning(
            "MQTT broker %s unreachable; devices fall back to long-polling; retrying",
            self.address,
        )

    def _on_disconnect(
        self,
        _client: mqtt.Client,
        _userdata: Any,
        _flags: mqtt.DisconnectFlags,
        reason_code: ReasonCode,
        _properties: Properties | None,
    ) -> None:
        if reason_code.is_failure:
            log.warning("lost the MQTT broker %s (%s); reconnecting", self.address, reason_code)

    def _on_message(self, _client: mqtt.Client, _userdata: Any, message: mqtt.MQTTMessage) -> None:
        parts = message.topic.split("/")
        if len(parts) == 4 and parts[3] == "reported":
            try:
                self._work.put_nowait(_Report(parts[2], bytes(message.payload)))
            except queue.Full:  # a flood of reports must not exhaust memory
                log.warning(
                    "MQTT report of %r dropped: %d reports waiting", parts[2], MAX_PENDING_WORK
                )

    # the worker thread: database work and publishing

    def _run(self) -> None:
        while True:
            try:
                item = self._work.get(timeout=self.resync_s)
            except queue.Empty:
                item = _Publish(_ALL)
            if item is None:
                return
            try:
                if isinstance(item, _Report):
                    self._store_report(item)
                else:
                    self._publish(item)
            except Exception:  # the worker must survive a database hiccup
                log.exception("MQTT worker: %s failed", type(item).__name__)

    def _publish(self, item: _Publish) -> None:
        if not self.client.is_connected():
            return  # on_connect publishes every device once the broker is back
        if item.force:
            self._published.clear()
        with transaction(self.sessions) as session:
            query = select(DeviceRow).order_by(DeviceRow.id)
            if item.device_ids is not None:
                query = query.where(DeviceRow.id.in_(item.device_ids))
            for device in session.scalars(query):
                desired = twin.desired_state(session, device=device, key=self.key)
                if self._published.get(device.id) == desired.etag:
                    continue
                self.client.publish(
                    DESIRED_TOPIC.format(serial=device.serial),
                    desired_payload(desired),
                    qos=1,
                    retain=True,
                )
                self._published[device.id] = desired.etag

    def _store_report(self, item: _Report) -> None:
        try:
            report = ReportIn.model_validate_json(item.payload)
        except ValidationError as exc:
            log.warning("MQTT report of device %s refused: %s", item.serial, exc)
            return
        with transaction(self.sessions) as session:
            device_id = session.scalar(select(DeviceRow.id).where(DeviceRow.serial == item.serial))
            if device_id is None:
                log.warning("MQTT report on the topic of unknown device %r ignored", item.serial)
                return
            reported_state.record_reported_state(
                session, device_id=device_id, report=report.model_dump(mode="json")
            )
