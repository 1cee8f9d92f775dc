"""Benchmark: approval → applied on 50 simulated devices, long-poll vs MQTT (issue 5).

Targets: a running device applies an approved set within 2 s via long-poll, within 1 s via
MQTT. Each mode gets its own ``exotune serve`` (embedded SQLite in a temporary data
directory, a free port, the admin made by ``exotune users create``): ``longpoll`` without
MQTT, the devices long-polling only; ``mqtt`` with ``EXOTUNE_MQTT_URL`` set and the devices
subscribed as well. Through the API: a clinician, then per device a subject, the device and
a session of the two. The devices are the real client (``exotune.device.client.DeviceClient``,
the server key pinned as at provisioning, the default 30 s long-poll) in
``--client-processes`` processes of threads, with no sample source, as ``exotune device run
--source none``: with no sample for 1 s the FSM is not running, so an accepted document is
applied by the client's housekeeping thread, which looks every 0.1 s.

The clinician approves ``--approvals`` manual sets (propose, then approve with the password
and If-Match) in bursts of 1..``--burst-max`` devices at once, the bursts arriving at random
(Poisson, ``--bursts-per-s``); a device gets its next approval once the last one is applied.

Latency = the moment the device's applier put the document in force
(``Applied.applied_at_local_s``) minus the moment the clinician's approve call returned;
both are ``time.time()`` of this machine. Also shown: from ``decided_at`` (server time, set
before the commit), to the document's first arrival at the device (before verification),
and to the server storing the device's report (its ``device.applied`` audit entry).

``.venv/bin/python benchmarks/bench_device_channel.py`` (``--quick``: 10 devices, 20
approvals). Results with the machine they ran on go into docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import platform
import random
import secrets
import shutil
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from exotune.core.types import Transition
from live_server import running_server
from machine import cpu_model, process_cpu_s

API = "/api/v1"
ADMIN = ("bench-admin@clinic.example", "quiet orchard lantern one")
CLINICIAN = ("bench-clinician@clinic.example", "quiet orchard lantern two")
MQTT_URL = "mqtt://127.0.0.1:1883"
TARGETS_S = {"longpoll": 2.0, "mqtt": 1.0}
APPLY_TIMEOUT_S = 30.0
READY_TIMEOUT_S = 60.0
# Client events that are the normal course of things; any other one is counted as an error.
BENIGN = (
    "running on the Table I",
    "pinned the provisioned",
    "server reachable",
    "accepted via",
    "applied at",
)


def machine_cpu() -> tuple[int, int]:
    """(busy, total) jiffies of all cores so far (/proc/stat)."""
    with open("/proc/stat", encoding="ascii") as stat:
        values = [int(v) for v in stat.readline().split()[1:]]
    idle = values[3] + values[4]  # idle + iowait
    return sum(values) - idle, sum(values)


def _ok(response: httpx.Response) -> Any:
    if response.status_code >= 300:
        raise RuntimeError(f"{response.request.method} {response.request.url}: {response.text}")
    return response.json()


def _seconds(iso: str) -> float:
    return datetime.fromisoformat(iso).timestamp()


# --- the server and the clinic -------------------------------------------------------------


@contextmanager
def clinic_server(data_dir: Path, mqtt_url: str | None) -> Iterator[tuple[str, int]]:
    """The server of one mode (long-poll only, or with MQTT); yields (url, pid)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("EXOTUNE_")}
    env["EXOTUNE_ALLOW_SELF_APPROVAL"] = "true"  # one clinician proposes and signs
    if mqtt_url is not None:
        env["EXOTUNE_MQTT_URL"] = mqtt_url
    with running_server(data_dir, env, admin=ADMIN) as served:
        yield served


def _login(api: httpx.Client, account: tuple[str, str]) -> dict[str, str]:
    form = {"username": account[0], "password": account[1]}
    token = _ok(api.post(f"{API}/auth/token", data=form))["access_token"]
    return {"Authorization": f"Bearer {token}"}


@dataclass(frozen=True)
class Device:
    """One provisioned device: its serial and token, and the subject of its session."""

    serial: str
    token: str
    device_id: int
    subject_id: int


def provision(api: httpx.Client, n_devices: int, tag: str) -> tuple[dict[str, str], list[Device]]:
    """A clinician, and per device a subject, the device and a session of the two."""
    admin = _login(api, ADMIN)
    user = {"email": CLINICIAN[0], "role": "clinician", "password": CLINICIAN[1]}
    _ok(api.post(f"{API}/users", json=user, headers=admin))
    clinician = _login(api, CLINICIAN)
    devices = []
    for k in range(n_devices):
        subject = _ok(
            api.post(
                f"{API}/subjects",
                json={"code": f"SB-{tag}-{k:02d}", "exo_model": "ewalk"},
                headers=clinician,
            )
        )
        serial = f"EW-{tag}-{k:02d}"  # unique per run: the broker keeps retained messages
        made = _ok(
            api.post(f"{API}/devices", json={"serial": serial, "exo_model": "ewalk"}, headers=admin)
        )
        body = {"subject_id": subject["id"], "device_id": made["id"]}
        _ok(api.post(f"{API}/sessions", json=body, headers=clinician))
        devices.append(Device(serial, made["token"], made["id"], subject["id"]))
    return clinician, devices


# --- the devices (in child processes) ------------------------------------------------------


def _device_process(
    url: str,
    devices: list[Device],
    key_b64: str,
    mqtt_url: str | None,
    state_root: str,
    out: Any,
    stop: Any,
) -> None:
    """Run the real client for each device until ``stop``; report what happens on ``out``."""
    from exotune.device.client import DeviceClient, DeviceConfig
    from exotune.device.document import public_key_from_base64

    class TimedClient(DeviceClient):
        """The real client, noting when each desired state arrives and by which path."""

        def handle_desired(self, desired: dict[str, Any], via: str) -> None:
            document = desired.get("threshold_set")
            set_id = document.get("threshold_set_id") if isinstance(document, dict) else None
            out.put(("received", self.config.serial, set_id, via, time.time()))
            super().handle_desired(desired, via)

    key = public_key_from_base64(key_b64)
    clients = []
    for device in devices:
        config = DeviceConfig(
            server_url=url,
            token=device.token,
            serial=device.serial,
            exo_model="ewalk",
            state_dir=Path(state_root) / device.serial,
            server_key=key,
            mqtt_url=mqtt_url,
        )

        def note(message: str, serial: str = device.serial) -> None:
            if not any(benign in message for benign in BENIGN):
                out.put(("event", serial, message, time.time()))

        # No sample source: grf_reference is only the calibration the FSM would need.
        clients.append(
            TimedClient(config, sample_rate_hz=100.0, grf_reference=700.0, on_event=note)
        )
    for client in clients:
        client.start()
    seen = [0] * len(clients)
    rejections: list[object] = [None] * len(clients)
    while not stop.wait(0.01):
        for i, client in enumerate(clients):
            serial, history = client.config.serial, client.applier.history
            for record in history[seen[i] :]:
                out.put(("applied", serial, record.threshold_set_id, record.applied_at_local_s))
            seen[i] = len(history)
            rejection = client.applier.last_rejection
            if rejection is not None and rejection is not rejections[i]:
                out.put(("event", serial, f"rejected: {rejection.reason}", time.time()))
            rejections[i] = rejection
    # DeviceClient.stop waits up to 2 s for a held long-poll: stop them all at once.
    stoppers = [threading.Thread(target=c.stop, kwargs={"flush": False}) for c in clients]
    for thread in stoppers:
        thread.start()
    for thread in stoppers:
        thread.join(timeout=30)


# --- one mode --------------------------------------------------------------------------------


@dataclass
class Approval:
    """One approval as the clinician saw it, and what the device did with it."""

    serial: str
    set_id: int | None = None
    version: int | None = None
    t_sent: float = 0.0
    t_response: float = 0.0
    decided_at: float = 0.0
    error: str | None = None


@dataclass
class Observed:
    """What the devices reported, keyed by (serial, threshold set id)."""

    received: dict[tuple[str, int], dict[str, float]] = field(default_factory=dict)
    applied: dict[tuple[str, int], float] = field(default_factory=dict)
    ready: dict[str, set[str]] = field(default_factory=lambda: {"long-poll": set(), "mqtt": set()})
    events: list[str] = field(default_factory=list)


class Phase:
    """The devices of one mode, the approvals, and the bookkeeping between them."""

    def __init__(self, devices: list[Device], out: Any) -> None:
        self.devices = {d.serial: d for d in devices}
        self.out = out
        self.seen = Observed()
        self.cond = threading.Condition()
        self.idle = set(self.devices)
        self.inflight: dict[str, Approval] = {}
        self.approvals: list[Approval] = []
        self._collector = threading.Thread(target=self._collect, daemon=True)
        self._collector.start()

    def _collect(self) -> None:
        while True:
            item = self.out.get()
            if item is None:
                return
            with self.cond:
                kind = item[0]
                if kind == "received":
                    _, serial, set_id, via, at = item
                    self.seen.ready[via].add(serial)
                    if set_id is not None:
                        self.seen.received.setdefault((serial, set_id), {}).setdefault(via, at)
                elif kind == "applied":
                    _, serial, set_id, at = item
                    self.seen.applied.setdefault((serial, set_id), at)
                    self._release_if_applied(serial)
                elif kind == "event":
                    self.seen.events.append(f"{item[1]}: {item[2]}")
                self.cond.notify_all()

    def _release_if_applied(self, serial: str) -> None:
        """Caller holds ``cond``."""
        approval = self.inflight.get(serial)
        if approval is not None and (serial, approval.set_id) in self.seen.applied:
            del self.inflight[serial]
            self.idle.add(serial)

    def wait_ready(self, paths: tuple[str, ...]) -> None:
        """Until every device had its first desired state by each path."""
        deadline = time.monotonic() + READY_TIMEOUT_S
        with self.cond:
            while not all(self.seen.ready[p] >= set(self.devices) for p in paths):
                if not self.cond.wait(timeout=max(0.0, deadline - time.monotonic())):
                    missing = {p: len(set(self.devices) - self.seen.ready[p]) for p in paths}
                    raise RuntimeError(
                        f"devices not following after {READY_TIMEOUT_S:g} s: {missing}"
                    )

    def approve(self, http: httpx.Client, approval: Approval, value: float) -> None:
        """Propose a manual set for the device's subject and approve it (password, If-Match)."""
        subject_id = self.devices[approval.serial].subject_id
        try:
            body = {"thresholds": {Transition.W_SD.value: value}}
            proposed = http.post(f"{API}/subjects/{subject_id}/threshold-sets", json=body)
            made = _ok(proposed)
            set_id = made["id"]
            # judged on the subject's labelled trials (none here: unproven), issue 16
            despite = made["metrics"].get("approve_despite") or []
            approval.t_sent = time.time()
            answer = http.post(
                f"{API}/threshold-sets/{set_id}/approve",
                json={
                    "password": CLINICIAN[1],
                    "meaning": "approved for use",
                    "approve_despite": despite,
                },
                headers={"If-Match": proposed.headers["ETag"]},
            )
            approval.t_response = time.time()
            approved = _ok(answer)
            approval.set_id, approval.version = set_id, int(approved["version"])
            approval.decided_at = _seconds(approved["decided_at"])
        except Exception as exc:  # counted; a lost exception would leave the device waiting
            approval.error = f"{type(exc).__name__}: {exc}"
        with self.cond:
            if approval.error is not None:
                del self.inflight[approval.serial]
                self.idle.add(approval.serial)
            else:
                self._release_if_applied(approval.serial)
            self.cond.notify_all()

    def _expire(self) -> None:
        """Give up on approvals not applied within APPLY_TIMEOUT_S (caller holds ``cond``)."""
        now = time.time()
        for serial, approval in list(self.inflight.items()):
            if approval.t_response and now - approval.t_response > APPLY_TIMEOUT_S:
                del self.inflight[serial]
                self.idle.add(serial)

    def run_approvals(self, url: str, headers: dict[str, str], args: argparse.Namespace) -> None:
        """Approve in random bursts for idle devices; return once each is applied or given up."""
        rng = random.Random(args.seed)
        low, high = Transition.W_SD.pair.bounds_deg
        local, opened = threading.local(), []

        def work(approval: Approval, value: float) -> None:
            if not hasattr(local, "http"):  # one connection per clinician thread
                local.http = httpx.Client(base_url=url, headers=headers, timeout=60.0)
                opened.append(local.http)
            self.approve(local.http, approval, value)

        submitted = 0
        next_burst = time.monotonic()
        with ThreadPoolExecutor(max_workers=args.burst_max) as pool:
            while submitted < args.approvals:
                time.sleep(max(0.0, next_burst - time.monotonic()))
                size = min(rng.randint(1, args.burst_max), args.approvals - submitted)
                with self.cond:
                    while not self.idle:
                        self.cond.wait(timeout=0.5)
                        self._expire()
                    chosen = rng.sample(sorted(self.idle), min(size, len(self.idle)))
                    burst = [Approval(serial) for serial in chosen]
                    for approval in burst:
                        self.idle.remove(approval.serial)
                        self.inflight[approval.serial] = approval
                        self.approvals.append(approval)
                for approval in burst:
                    pool.submit(work, approval, round(rng.uniform(low, high), 2))
                submitted += len(burst)
                next_burst += rng.expovariate(args.bursts_per_s)
        for http in opened:
            http.close()
        with self.cond:
            while self.inflight:
                self.cond.wait(timeout=0.5)
                self._expire()


@dataclass
class ModeResult:
    """The latencies (seconds, per approval; nan when missing) and the costs of one mode."""

    mode: str
    approvals: list[Approval]
    columns: dict[str, np.ndarray]
    errors: list[str]
    first_path: dict[str, int]
    cpu: dict[str, float]


def _cpu_s(pids: dict[str, list[int]]) -> dict[str, float]:
    return {name: sum(process_cpu_s(pid) for pid in group) for name, group in pids.items()}


def _stop_devices(workers: list[Any], stop: Any) -> None:
    """Stop the device processes (before the server: it waits for their held long-polls)."""
    stop.set()
    for worker in workers:
        worker.join(timeout=60)
        if worker.is_alive():
            worker.terminate()
            worker.join(timeout=10)


def run_mode(mode: str, args: argparse.Namespace, tag: str) -> ModeResult:
    """Start a server and the devices for one mode, approve, and collect the latencies."""
    mqtt_url = args.mqtt_url if mode == "mqtt" else None
    data_dir = Path(tempfile.mkdtemp(prefix=f"bench-device-channel-{mode}-"))
    context = mp.get_context("spawn")
    out, stop = context.Queue(), context.Event()
    workers: list[Any] = []
    phase = None
    try:
        with (
            clinic_server(data_dir, mqtt_url) as (url, server_pid),
            httpx.Client(base_url=url, timeout=60.0) as api,
        ):
            try:
                clinician, devices = provision(api, args.devices, f"{tag}{mode[0].upper()}")
                key_b64 = _ok(api.get(f"{API}/device/signing-key"))["public_key"]
                phase = Phase(devices, out)
                state_root = str(data_dir / "devices")
                for p in range(args.client_processes):
                    group = devices[p :: args.client_processes]
                    process_args = (url, group, key_b64, mqtt_url, state_root, out, stop)
                    workers.append(
                        context.Process(target=_device_process, args=process_args, daemon=True)
                    )
                    workers[-1].start()
                phase.wait_ready(("long-poll", "mqtt") if mqtt_url else ("long-poll",))
                time.sleep(1.0)
                pids = {
                    "server": [server_pid],
                    "clients": [w.pid for w in workers],
                    "bench": [os.getpid()],  # the clinician's calls and the bookkeeping
                }
                idle0 = _cpu_s(pids)
                time.sleep(args.idle_s)
                cpu0, m0, t0 = _cpu_s(pids), machine_cpu(), time.monotonic()
                phase.run_approvals(url, clinician, args)
                time.sleep(1.0)  # the last reports reach the server
                t1, m1, cpu1 = time.monotonic(), machine_cpu(), _cpu_s(pids)
                with phase.cond:  # what comes once the clients stop (MQTT disconnects) is no error
                    events = list(phase.seen.events)
                audit = _applied_audit(api, _login(api, ADMIN))
            finally:
                _stop_devices(workers, stop)
    finally:
        out.put(None)
        if args.keep:
            print(f"data directory kept: {data_dir}")
        else:
            shutil.rmtree(data_dir, ignore_errors=True)
        if mqtt_url is not None and phase is not None:
            clear_retained(mqtt_url, list(phase.devices))
    seconds = t1 - t0
    cpu = {name: (cpu1[name] - cpu0[name]) / seconds for name in pids}
    cpu |= {f"{name} idle": (cpu0[name] - idle0[name]) / args.idle_s for name in pids}
    cpu |= {"machine": (m1[0] - m0[0]) / max(1, m1[1] - m0[1]), "seconds": seconds}
    return summarize(mode, phase, events, audit, {d.serial: d.device_id for d in devices}, cpu)


def _applied_audit(api: httpx.Client, admin: dict[str, str]) -> dict[tuple[int, int], float]:
    """When the server stored each applied report: (device id, version) → audit time."""
    found: dict[tuple[int, int], float] = {}
    offset = 0
    while True:
        params = {"action": "device.applied", "limit": 1000, "offset": offset}
        page = _ok(api.get(f"{API}/audit", params=params, headers=admin))
        for entry in page:
            version = (entry.get("after") or {}).get("applied_version")
            if version is not None:
                key = (int(entry["entity_id"]), int(version))
                found[key] = min(found.get(key, np.inf), _seconds(entry["at"]))
        if len(page) < 1000:
            return found
        offset += 1000


def clear_retained(mqtt_url: str, serials: list[str]) -> None:
    """Clear the retained desired messages the server left on the broker for these devices."""
    import paho.mqtt.client as paho
    from paho.mqtt.enums import CallbackAPIVersion

    from exotune.device.mqtt import desired_topic

    host, _, port = mqtt_url.removeprefix("mqtt://").partition(":")
    client = paho.Client(CallbackAPIVersion.VERSION2)
    try:
        client.connect(host, int(port or 1883))
        client.loop_start()
        for serial in serials:
            client.publish(desired_topic(serial), b"", qos=1, retain=True).wait_for_publish(5)
        client.disconnect()
        client.loop_stop()
    except (OSError, RuntimeError, ValueError) as exc:
        print(f"could not clear the retained messages: {exc}")


def summarize(
    mode: str,
    phase: Phase | None,
    events: list[str],
    audit: dict[tuple[int, int], float],
    device_ids: dict[str, int],
    cpu: dict[str, float],
) -> ModeResult:
    """Per-approval latencies, the errors, and which path delivered first."""
    assert phase is not None
    seen, nan = phase.seen, float("nan")
    cols: dict[str, list[float]] = {key: [] for key, _ in ROWS}
    errors = [f"{a.serial}: approval failed: {a.error}" for a in phase.approvals if a.error]
    first_path: dict[str, int] = {}
    for a in phase.approvals:
        if a.error is not None or a.set_id is None:
            continue
        key = (a.serial, a.set_id)
        arrived = seen.received.get(key, {})
        applied = seen.applied.get(key, nan)
        reported = audit.get((device_ids[a.serial], a.version or -1), nan)
        if key not in seen.applied:
            errors.append(f"{a.serial}: set {a.set_id} not applied within {APPLY_TIMEOUT_S:g} s")
        if arrived:
            first = min(arrived, key=arrived.__getitem__)
            first_path[first] = first_path.get(first, 0) + 1
        for name, value in (
            ("approve", a.t_response - a.t_sent),
            ("to_longpoll", arrived.get("long-poll", nan) - a.t_response),
            ("to_mqtt", arrived.get("mqtt", nan) - a.t_response),
            ("to_received", min(arrived.values(), default=nan) - a.t_response),
            ("received_to_applied", applied - min(arrived.values(), default=nan)),
            ("to_applied", applied - a.t_response),
            ("decided_to_applied", applied - a.decided_at),
            ("to_reported", reported - a.t_response),
        ):
            cols[name].append(value)
    errors += events
    return ModeResult(
        mode, phase.approvals, {k: np.array(v) for k, v in cols.items()}, errors, first_path, cpu
    )


# --- the report ------------------------------------------------------------------------------

ROWS = (
    ("approve", "approve call (the clinician's round trip)"),
    ("to_received", "response → document at the device (first path)"),
    ("to_longpoll", "response → document at the device by long-poll"),
    ("to_mqtt", "response → document at the device by MQTT"),
    ("received_to_applied", "document at the device → applied (the client's part)"),
    ("to_applied", "**response → applied** (the latency)"),
    ("decided_to_applied", "decided_at → applied"),
    ("to_reported", "response → report stored (device.applied audit)"),
)


def print_results(results: list[ModeResult]) -> None:
    """One table per mode (milliseconds), the CPU, then the MQTT / long-poll ratios."""
    for r in results:
        cpu = r.cpu
        busy = cpu["machine"] * (os.cpu_count() or 1)
        ours = cpu["server"] + cpu["clients"] + cpu["bench"]
        print(
            f"\n{r.mode}: {len(r.approvals)} approvals in {cpu['seconds']:.1f} s, "
            f"{len(r.errors)} errors, first path {r.first_path}\n"
            f"CPU in cores while approving: server {cpu['server']:.2f}, device clients "
            f"{cpu['clients']:.2f}, this script {cpu['bench']:.2f}; the machine {busy:.2f} of "
            f"{os.cpu_count()} (other processes and the broker {max(0.0, busy - ours):.2f}). "
            f"Idle, before approving: server {cpu['server idle']:.2f}, "
            f"clients {cpu['clients idle']:.2f}"
        )
        print(f"| measure | n | p50 ms | p95 ms | p99 ms | max ms | ≤ {TARGETS_S[r.mode]:g} s |")
        print("|---|---:|---:|---:|---:|---:|---:|")
        for key, label in ROWS:
            values = r.columns[key][~np.isnan(r.columns[key])] * 1e3
            if not len(values):
                continue
            p50, p95, p99 = np.percentile(values, [50, 95, 99])
            within = f"{np.mean(values <= TARGETS_S[r.mode] * 1e3):.0%}"
            if key == "approve":
                within = "—"  # the targets are for the device, not for the clinician's call
            print(
                f"| {label} | {len(values)} | {p50:.0f} | {p95:.0f} | {p99:.0f} | "
                f"{values.max():.0f} | {within} |"
            )
        for error in r.errors[:10]:
            print(f"error ({r.mode}): {error}")
    by_mode = {r.mode: r.columns["to_applied"] for r in results}
    if {"longpoll", "mqtt"} <= set(by_mode):
        lp, mq = (by_mode[m][~np.isnan(by_mode[m])] for m in ("longpoll", "mqtt"))
        if len(lp) and len(mq):
            ratios = [np.percentile(mq, q) / np.percentile(lp, q) for q in (50, 95, 99)]
            print(
                "\nMQTT / long-poll, response → applied: "
                + ", ".join(f"p{q} {x:.2f}x" for q, x in zip((50, 95, 99), ratios, strict=True))
            )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10 devices, 20 approvals")
    parser.add_argument("--devices", type=int, default=None, help="default 50 (10 with --quick)")
    parser.add_argument("--approvals", type=int, default=None, help="default 100 (20 with --quick)")
    parser.add_argument("--modes", default="longpoll,mqtt")
    parser.add_argument("--mqtt-url", default=MQTT_URL)
    parser.add_argument("--client-processes", type=int, default=2)
    parser.add_argument("--burst-max", type=int, default=4, help="approvals at once, at most")
    parser.add_argument("--bursts-per-s", type=float, default=1.0)
    parser.add_argument("--idle-s", type=float, default=3.0, help="CPU sampled before approving")
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--keep", action="store_true", help="keep the data directories")
    args = parser.parse_args()
    args.devices = args.devices or (10 if args.quick else 50)
    args.approvals = args.approvals or (20 if args.quick else 100)
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    if not set(modes) <= set(TARGETS_S):
        parser.error(f"--modes takes {', '.join(TARGETS_S)}")
    print(
        f"machine: {platform.machine()}, {cpu_model()}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}; {args.devices} devices in "
        f"{args.client_processes} client processes, {args.approvals} approvals per mode in "
        f"bursts of 1–{args.burst_max} at {args.bursts_per_s:g} bursts/s; one server process"
    )
    # SIGTERM unwinds like Ctrl-C: the server, the device processes and the data go away.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
    tag = secrets.token_hex(2).upper()
    results = [run_mode(mode, args, tag) for mode in modes]
    print_results(results)
    if any(r.errors for r in results):
        raise SystemExit(1)


if __name__ == "__main__":
    main()
