"""Chunks over MQTT end to end (issue 21): the device client, a broker with the deploy ACL,
a real server; through a broker restart and a server kill nothing is lost or stored twice.

Each test runs a Mosquitto of its own (the ``mosquitto`` binary, on a free loopback port)
with deploy/mosquitto/exotune.acl and a password file: users log in as in production
(``exotune-server``, each device as its serial). Skipped without the binary unless
EXOTUNE_REQUIRE_MQTT=1.
"""

from __future__ import annotations

import os
import queue
import random
import shutil
import socket
import subprocess
import threading
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import paho.mqtt.client as mqtt
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from exotune.device.client import DeviceClient, DeviceConfig
from exotune.device.mqtt_uploader import ack_topic, chunk_topic

from .helpers import API, grf_reference, ok, samples_of, simulated, start_clinic

DEPLOY = Path(__file__).resolve().parents[2] / "deploy" / "mosquitto"
SERVER_USER, PASSWORD = "exotune-server", "broker-test-password"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _port_open(port: int) -> bool:
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=1):
            return True
    except OSError:
        return False


def _wait(condition: Any, timeout_s: float, what: str = "a condition") -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


class DeployBroker:
    """Mosquitto with the deploy ACL and a password file, on its own port; restartable."""

    def __init__(self, root: Path, users: list[str]) -> None:
        binary = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
        passwd = shutil.which("mosquitto_passwd") or "/usr/bin/mosquitto_passwd"
        if not (Path(binary).exists() and Path(passwd).exists()):
            message = "no mosquitto / mosquitto_passwd binary for a broker with the deploy ACL"
            if os.environ.get("EXOTUNE_REQUIRE_MQTT") == "1":
                pytest.fail(message + " and EXOTUNE_REQUIRE_MQTT=1")
            pytest.skip(message)
        self.binary, self.root, self.port = binary, root, _free_port()
        root.mkdir(parents=True, exist_ok=True)
        passwords = root / "exotune.passwd"
        for i, user in enumerate(users):
            create = ["-c"] if i == 0 else []
            subprocess.run([passwd, *create, "-b", str(passwords), user, PASSWORD], check=True)
        shutil.copyfile(DEPLOY / "exotune.acl", root / "exotune.acl")
        # The deploy file's access rules; its listeners, TLS and persistence are the host's.
        # Started as root, mosquitto would drop to its own user, who cannot read tmp_path.
        stay = "user root\n" if os.geteuid() == 0 else ""
        (root / "mosquitto.conf").write_text(
            f"{stay}per_listener_settings false\nallow_anonymous false\n"
            f"password_file {passwords}\nacl_file {root / 'exotune.acl'}\npersistence false\n"
            f"listener {self.port} 127.0.0.1\nprotocol mqtt\n"
        )
        self.process: subprocess.Popen[bytes] | None = None

    def url(self, user: str) -> str:
        return f"mqtt://{user}:{PASSWORD}@127.0.0.1:{self.port}"

    def start(self) -> None:
        with (self.root / "mosquitto.log").open("ab") as out:
            self.process = subprocess.Popen(
                [self.binary, "-c", str(self.root / "mosquitto.conf")],
                stdout=out,
                stderr=subprocess.STDOUT,
            )
        process = self.process
        log = self.root / "mosquitto.log"
        _wait(lambda: _port_open(self.port) or process.poll() is not None, 30, "mosquitto to start")
        assert process.poll() is None, f"mosquitto exited: {log.read_text()}"

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            self.process.wait(timeout=30)
        _wait(lambda: not _port_open(self.port), 30, "mosquitto to stop")


class Peer:
    """A paho client logged in as ``user`` that collects the messages of its subscriptions."""

    def __init__(self, broker: DeployBroker, user: str, *topics: str) -> None:
        self.messages: queue.Queue[tuple[str, bytes]] = queue.Queue()
        subscribed = threading.Semaphore(0)
        self.client = mqtt.Client(CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
        self.client.username_pw_set(user, PASSWORD)
        self.client.on_message = lambda _c, _u, m: self.messages.put((m.topic, bytes(m.payload)))
        self.client.on_subscribe = lambda *_args: subscribed.release()
        self.client.connect("127.0.0.1", broker.port)
        self.client.loop_start()
        for topic in topics:
            self.client.subscribe(topic, qos=1)
            assert subscribed.acquire(timeout=5)

    def publish(self, topic: str, payload: bytes) -> None:
        self.client.publish(topic, payload, qos=1).wait_for_publish(5)

    def received(self, timeout_s: float) -> list[tuple[str, bytes]]:
        """Every message that arrives within ``timeout_s``."""
        found, deadline = [], time.monotonic() + timeout_s
        while (left := deadline - time.monotonic()) > 0:
            try:
                found.append(self.messages.get(timeout=left))
            except queue.Empty:
                break
        return found

    def close(self) -> None:
        self.client.disconnect()
        self.client.loop_stop()


def test_the_deploy_acl_keeps_each_device_to_its_own_chunk_and_ack_topics(
    tmp_path: Path,
) -> None:
    broker = DeployBroker(tmp_path / "broker", [SERVER_USER, "EW-A", "EW-B"])
    broker.start()
    server = device_a = device_b = None
    try:
        server = Peer(broker, SERVER_USER, "$share/exotune/exotune/devices/+/chunks/#")
        device_a = Peer(broker, "EW-A", ack_topic("EW-A"), ack_topic("EW-B"))
        device_b = Peer(broker, "EW-B", ack_topic("EW-B"))
        device_a.publish(chunk_topic("EW-A", 7, 0), b"own")
        device_a.publish(chunk_topic("EW-B", 7, 1), b"posing as EW-B")  # dropped by the ACL
        device_a.publish(ack_topic("EW-B"), b"a forged acknowledgement")  # dropped too
        assert server.received(1.5) == [(chunk_topic("EW-A", 7, 0), b"own")]
        assert device_b.received(0.5) == []  # no forged acknowledgement reached EW-B
        server.publish(ack_topic("EW-A"), b"to A")
        server.publish(ack_topic("EW-B"), b"to B")
        assert device_a.received(1.0) == [(ack_topic("EW-A"), b"to A")]  # not B's
        assert device_b.received(0.5) == [(ack_topic("EW-B"), b"to B")]
    finally:
        for peer in (server, device_a, device_b):
            if peer is not None:
                peer.close()
        broker.stop()


def _client(config: DeviceConfig, reference: float, events: list[str]) -> DeviceClient:
    return DeviceClient(
        config,
        sample_rate_hz=100.0,
        grf_reference=reference,
        rng=random.Random(0),
        on_event=events.append,
    )


def test_the_client_over_mqtt_loses_nothing_through_a_broker_restart_and_a_server_kill(
    tmp_path: Path,
) -> None:
    serial = f"EW-MQ-{uuid.uuid4().hex[:6]}"
    broker = DeployBroker(tmp_path / "broker", [SERVER_USER, serial])
    broker.start()
    clinic = start_clinic(
        tmp_path / "data",
        EXOTUNE_MQTT_URL=broker.url(SERVER_USER),
        EXOTUNE_MQTT_ACCEPT_CHUNKS="true",
    )
    client = None
    try:
        device = clinic.provision(serial, f"SIM-{serial[-6:].upper()}")
        sim = simulated()
        samples = samples_of(sim, time.time())
        cuts = [len(samples) * k // 4 for k in range(5)]
        config = DeviceConfig(
            server_url=clinic.url,
            token=device.token,
            serial=serial,
            exo_model="ewalk",
            state_dir=tmp_path / "device",
            mqtt_url=broker.url(serial),
            upload_transport="mqtt",
            chunk_s=0.5,
            long_poll_s=3.0,
        )
        events: list[str] = []
        client = _client(config, grf_reference(sim), events).start()
        _wait(lambda: client.status().desired_trial_id == device.trial_id, 10, "the trial")
        modes = [client.feed(s).value for s in samples[cuts[0] : cuts[1]]]
        _wait(lambda: client.uploader.stats.created >= 5, 20, "chunks acknowledged over MQTT")

        broker.stop()  # the broker goes away: the device spools
        modes += [client.feed(s).value for s in samples[cuts[1] : cuts[2]]]
        assert client.spool.pending_count() > 0
        broker.start()  # same port: paho reconnects, on both sides
        _wait(lambda: client.spool.pending_count() == 0, 60, "the spool to drain after the broker")

        clinic.server.kill()  # chunks in flight lose their acknowledgement: sent again
        modes += [client.feed(s).value for s in samples[cuts[2] : cuts[3]]]
        time.sleep(1.0)
        assert client.spool.pending_count() > 0
        clinic.server.start()
        modes += [client.feed(s).value for s in samples[cuts[3] :]]
        assert client.flush(90), (client.status(), events[-10:])
        stats = client.uploader.stats
        client.stop()
        client = None

        with clinic.client() as http:
            trial = ok(http.get(f"{API}/trials/{device.trial_id}"))
            stored = ok(http.get(f"{API}/trials/{device.trial_id}/samples"))
        n, per = len(samples), 50
        assert trial["sample_count"] == n
        assert trial["chunk_count"] == -(-n // per)
        assert trial["missing_seqs"] == []
        assert stored["fsm_mode"] == modes
        angle = np.asarray(sim.trial.thigh_angle_deg, dtype=np.float32)
        assert np.array_equal(np.asarray(stored["thigh_angle_deg"], dtype=np.float32), angle)
        assert stats.dead == 0
        assert stats.created <= trial["chunk_count"]  # a 201 is a new row; re-sends were 200
    finally:
        if client is not None:
            client.stop()
        clinic.server.stop()
        broker.stop()


def test_transport_mqtt_needs_a_broker_url(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from exotune.cli import app

    token = tmp_path / "token"
    token.write_text("t")
    args = ["device", "run", "--server", "http://127.0.0.1:1", "--token-file", str(token)]
    args += ["--spool", str(tmp_path / "s"), "--serial", "EW-1", "--exo", "ewalk"]
    result = CliRunner().invoke(app, [*args, "--transport", "mqtt"])
    assert result.exit_code == 2
    assert "--transport mqtt needs --mqtt" in result.stderr
    result = CliRunner().invoke(app, [*args, "--transport", "carrier-pigeon"])
    assert result.exit_code == 2
    assert "--transport must be http or mqtt" in result.stderr
