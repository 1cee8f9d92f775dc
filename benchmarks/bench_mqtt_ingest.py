"""Benchmark: chunks over MQTT against PUT through one real server, in one run (issue 21).

Starts a Mosquitto of its own (anonymous, a free loopback port) and ``exotune serve`` (one
process, embedded SQLite, ``EXOTUNE_MQTT_ACCEPT_CHUNKS=true``, the per-device rate limit
lifted), registers ``--devices`` devices with a session each, and per case a recording
trial per device. Each device sends the device client's chunks (binary EXO1, 0.1 s at
500 Hz: 50 samples with angle, GRF, velocity and mode) for ``--seconds``:

- ``put``: ``PUT …/chunks/{seq}`` over one keep-alive httpx connection, the next chunk after
  the answer (as device/uploader.py sends);
- ``mqtt 1``: published QoS 1 on ``…/chunks/<trial>/<seq>``, the next after the server's
  acknowledgement (latency per chunk comparable with the PUT's);
- ``mqtt W``: up to W chunks in flight per device, as device/mqtt_uploader.py sends.

The latency is publish (or request) to acknowledgement (or answer). Afterwards every trial
is read back: each chunk stored exactly once, no gap. The device clients run in this
process (threads), beside the server on the same machine; the server's CPU time is measured.

``.venv/bin/python benchmarks/bench_mqtt_ingest.py [--devices 10] [--seconds 10]``; results
with the machine go into docs/benchmarks.md ("Chunks over MQTT").
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import paho.mqtt.client as mqtt
from paho.mqtt.enums import CallbackAPIVersion

from bench_ingest import (
    ADMIN_EMAIL,
    ADMIN_PASSWORD,
    API,
    Case,
    chunk_body,
    device_signals,
    register_devices,
    start_trials,
    stored_exactly_once,
)
from exotune.server.push.mqtt_chunks import no_delay
from live_server import exotune_command, free_port, postgres_database, running_server
from machine import cpu_model, process_cpu_s

CASE = Case("binary", 500.0, 0.1)


@dataclass
class Sent:
    """What one device's sender saw."""

    latencies_s: list[float] = field(default_factory=list)
    statuses: dict[int, int] = field(default_factory=dict)
    timeouts: int = 0  # waits of 5 s for an acknowledgement that did not come


@contextmanager
def private_broker(root: Path) -> Iterator[str]:
    """A Mosquitto on a free loopback port; yields its URL."""
    binary = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    port = free_port()
    config = root / "mosquitto.conf"
    stay = "user root\n" if os.geteuid() == 0 else ""
    config.write_text(
        f"{stay}listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n"
        "max_queued_messages 10000\nset_tcp_nodelay true\n"
    )
    process = subprocess.Popen([binary, "-c", str(config)], stderr=subprocess.DEVNULL)
    time.sleep(0.5)
    try:
        yield f"mqtt://127.0.0.1:{port}"
    finally:
        process.terminate()
        process.wait(timeout=30)


def send_put(url: str, token: str, trial_id: int, seed: int, stop_at: float, out: Sent) -> None:
    """One device PUTting chunks one at a time until ``stop_at``."""
    signals, t_start = device_signals(CASE.sample_rate_hz, seed), 1000.0
    headers = {"Authorization": f"Bearer {token}", "Content-Type": "application/octet-stream"}
    with httpx.Client(base_url=url, timeout=30) as http:
        seq = 0
        while time.monotonic() < stop_at:
            body = chunk_body(CASE, signals, seq, t_start)
            started = time.perf_counter()
            status = http.put(
                f"{API}/device/trials/{trial_id}/chunks/{seq}", content=body, headers=headers
            ).status_code
            out.latencies_s.append(time.perf_counter() - started)
            out.statuses[status] = out.statuses.get(status, 0) + 1
            seq += 1


def send_mqtt(
    broker: str, serial: str, trial_id: int, seed: int, stop_at: float, window: int, out: Sent
) -> None:
    """One device publishing chunks with up to ``window`` unacknowledged, until ``stop_at``."""
    signals, t_start = device_signals(CASE.sample_rate_hz, seed), 1000.0
    sent_at: dict[int, float] = {}
    room = threading.Condition()
    subscribed = threading.Event()

    def on_ack(_client: object, _userdata: object, message: mqtt.MQTTMessage) -> None:
        ack = json.loads(message.payload)
        with room:
            started = sent_at.pop(ack["seq"], None)
            if started is not None:
                out.latencies_s.append(time.perf_counter() - started)
                out.statuses[ack["status"]] = out.statuses.get(ack["status"], 0) + 1
            room.notify()

    host, port = broker.removeprefix("mqtt://").split(":")
    client = mqtt.Client(CallbackAPIVersion.VERSION2, protocol=mqtt.MQTTv5)
    client.on_message = on_ack
    client.on_subscribe = lambda *_args: subscribed.set()
    client.connect(host, int(port))
    no_delay(client)  # as device/mqtt_uploader.py does
    client.subscribe(f"exotune/devices/{serial}/acks", qos=1)
    client.loop_start()
    subscribed.wait(10)
    seq = 0
    try:
        while time.monotonic() < stop_at:
            with room:
                if not room.wait_for(lambda: len(sent_at) < window, timeout=5):
                    out.timeouts += 1
                sent_at[seq] = time.perf_counter()
            topic = f"exotune/devices/{serial}/chunks/{trial_id}/{seq}"
            client.publish(topic, chunk_body(CASE, signals, seq, t_start), qos=1)
            seq += 1
        with room:  # the last acknowledgements
            room.wait_for(lambda: not sent_at, timeout=30)
    finally:
        client.disconnect()
        client.loop_stop()


def run_case(
    name: str, api: httpx.Client, admin: dict[str, str], devices: list[tuple[str, str, int]],
    *, url: str, broker: str, pid: int, seconds: float, window: int,
) -> dict[str, object]:  # fmt: skip
    """One transport: every device sends for ``seconds``; the figures and the read-back."""
    trials = start_trials(api, admin, [session for _, _, session in devices])
    results = [Sent() for _ in devices]
    stop_at = time.monotonic() + seconds
    threads = []
    for k, ((serial, token, _), trial_id, out) in enumerate(
        zip(devices, trials, results, strict=True)
    ):
        if name == "put":
            args: tuple[object, ...] = (url, token, trial_id, k, stop_at, out)
            threads.append(threading.Thread(target=send_put, args=args))
        else:
            args = (broker, serial, trial_id, k, stop_at, window, out)
            threads.append(threading.Thread(target=send_mqtt, args=args))
    cpu_before, started = process_cpu_s(pid), time.perf_counter()
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    wall_s, cpu_s = time.perf_counter() - started, process_cpu_s(pid) - cpu_before
    latencies = np.array([x for r in results for x in r.latencies_s])
    statuses: dict[int, int] = {}
    for r in results:
        for status, n in r.statuses.items():
            statuses[status] = statuses.get(status, 0) + n
    problems = []
    for trial_id, r in zip(trials, results, strict=True):
        problems += stored_exactly_once(
            api, admin, [trial_id], len(r.latencies_s), CASE.samples_per_chunk
        )
    chunks = len(latencies)
    return {
        "case": name,
        "chunks": chunks,
        "chunks_per_s": chunks / wall_s,
        "samples_per_s": chunks * CASE.samples_per_chunk / wall_s,
        "p50_ms": 1000 * float(np.percentile(latencies, 50)),
        "p99_ms": 1000 * float(np.percentile(latencies, 99)),
        "server_cpu_ms_per_chunk": 1000 * cpu_s / max(chunks, 1),
        "statuses": statuses,
        "ack_timeouts": sum(r.timeouts for r in results),
        "problems": problems,
    }


def main() -> None:
    """Run PUT, MQTT stop-and-wait and MQTT windowed in one server; print a Markdown table."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--devices", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--window", type=int, default=32)
    parser.add_argument(
        "--postgres",
        metavar="ADMIN_URL",
        help="run on a new database of this PostgreSQL server (postgresql://postgres@host/db) "
        "instead of the embedded SQLite",
    )
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="exotune-bench-mqtt-") as tmp, ExitStack() as stack:
        root = Path(tmp)
        with private_broker(root) as broker:
            env = os.environ | {
                "EXOTUNE_INGEST_MAX_CHUNKS_PER_S_PER_DEVICE": "100000",
                "EXOTUNE_MQTT_URL": broker,
                "EXOTUNE_MQTT_ACCEPT_CHUNKS": "true",
            }
            (root / "data").mkdir()
            if args.postgres:
                env["EXOTUNE_DATABASE_URL"] = stack.enter_context(postgres_database(args.postgres))
                upgrade = [exotune_command(), "db", "upgrade"]
                subprocess.run(upgrade, env=env, check=True, capture_output=True, timeout=300)
            admin_login = (ADMIN_EMAIL, ADMIN_PASSWORD)
            with running_server(root / "data", env, admin=admin_login) as (url, pid):
                with httpx.Client(base_url=url, timeout=60) as api:
                    admin, registered = register_devices(api, args.devices)
                devices = [
                    (f"EW-B{k:02d}", token, session)
                    for k, (token, session) in enumerate(registered)
                ]
                time.sleep(1.0)  # the server's MQTT subscription is in place by now
                rows = []
                for name, window in (
                    ("put", 1),
                    ("mqtt 1", 1),
                    (f"mqtt {args.window}", args.window),
                ):
                    with httpx.Client(base_url=url, timeout=60) as api:
                        rows.append(
                            run_case(
                                name, api, admin, devices, url=url, broker=broker, pid=pid,
                                seconds=args.seconds, window=window,
                            )
                        )  # fmt: skip
    print(
        f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.machine()}, "
        f"{cpu_model()}, {os.cpu_count()} cores, Python {platform.python_version()}; "
        f"{args.devices} devices × {args.seconds:g} s, {CASE.name}, "
        f"{'PostgreSQL' if args.postgres else 'SQLite'}\n"
    )
    print("| transport | chunks | chunks/s | samples/s | p50 ms | p99 ms | server CPU ms/chunk |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for row in rows:
        print(
            f"| {row['case']} | {row['chunks']} | {row['chunks_per_s']:.0f} | "
            f"{row['samples_per_s']:.0f} | {row['p50_ms']:.1f} | {row['p99_ms']:.1f} | "
            f"{row['server_cpu_ms_per_chunk']:.2f} |"
        )
    for row in rows:
        print(
            f"{row['case']}: answers {row['statuses']}, {row['ack_timeouts']} acknowledgement "
            f"timeouts; read back: {row['problems'] or 'ok'}"
        )


if __name__ == "__main__":
    main()
