"""Faults: the server killed (SIGKILL) mid-stream and mid-approval, a full or read-only disk
under SQLite, PostgreSQL restarted under load, the MQTT broker gone.

The promise (docs/reliability.md): no sample or label acknowledged is lost and none is
stored twice; an approval happened completely (approved, with its audit entry, on the
device twin) or not at all; the audit chain verifies after every fault. Each fault is
real: ``exotune serve`` is a process of its own and gets SIGKILL, the disk is a tmpfs of
a few hundred kilobytes, PostgreSQL and Mosquitto are private instances that are stopped
and started again. Quick budgets in the normal test run, more rounds with
``EXOTUNE_RELIABILITY=full``.
"""

from __future__ import annotations

import errno
import json
import os
import queue
import random
import sqlite3
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import paho.mqtt.client as mqtt
import pytest
from paho.mqtt.enums import CallbackAPIVersion

from api.helpers import acknowledging
from api.test_live_server import PASSWORD
from device.helpers import grf_reference, samples_of, served_server_key
from device.helpers import simulated as walking_trial
from exotune.device.client import DeviceClient, DeviceConfig
from exotune.device.uploader import Attempt, Outcome
from exotune.server.settings import Settings

from ._faults_support import (
    API,
    EXOTUNE,
    Chunks,
    Clinic,
    DeviceUpload,
    PrivateMosquitto,
    PrivatePostgres,
    Provisioned,
    assert_stored_once,
    full_run_only_on_postgresql,
    need,
    new_clinic,
    ok,
    record_figures,
    running_clinic,
    wait_for,
)
from .conftest import budget

# Kills, restarts and full disks on a starved machine turn into waits past their deadlines
# (seen with 4 xdist workers at load average 16): these run alone, after the parallel pass.
pytestmark = pytest.mark.serial

# ----- SIGKILL during ingestion --------------------------------------------------------

KILLS_DURING_INGESTION = budget(1, 8)
INGEST_DEVICES = 2
CHUNKS_PER_DEVICE = budget(40, 300)


def stream(upload: DeviceUpload, chunks: Chunks, count: int, stop: threading.Event) -> None:
    """Spool ``count`` chunks one after another and send them (the device's upload loop)."""
    spooled = 0
    while not stop.is_set():
        if spooled < count:
            upload.spool_chunk(chunks, spooled)
            spooled += 1
        elif not upload.spool.pending_count():
            return
        upload.uploader.run_once()


def acknowledged(uploads: list[DeviceUpload]) -> int:
    """Chunks the server has acknowledged to these devices so far."""
    return sum(u.uploader.stats.acknowledged for u in uploads)


def acknowledged_at_least(uploads: list[DeviceUpload], count: int) -> Callable[[], bool]:
    """A condition for ``wait_for``: ``count`` chunks acknowledged."""
    return lambda: acknowledged(uploads) >= count


def answered_at_least(uploads: list[DeviceUpload], count: int) -> Callable[[], bool]:
    """A condition for ``wait_for``: ``count`` answers (or transport errors) in all."""
    return lambda: sum(len(u.statuses) for u in uploads) >= count


def test_sigkill_during_ingestion_loses_and_doubles_nothing(
    settings: Settings, tmp_path: Path
) -> None:
    full_run_only_on_postgresql(settings)
    chunks = Chunks.of(CHUNKS_PER_DEVICE)
    total = INGEST_DEVICES * CHUNKS_PER_DEVICE
    rng = random.Random(8)
    with running_clinic(settings) as clinic:
        server = clinic.server
        devices = [
            clinic.provision(f"EW-REL-KILL-{k}", f"S-REL-1{k}") for k in range(INGEST_DEVICES)
        ]
        uploads = [
            DeviceUpload.open(tmp_path / f"spool-{d.serial}.sqlite", server.url, d) for d in devices
        ]
        stop = threading.Event()
        threads = [
            threading.Thread(target=stream, args=(u, chunks, CHUNKS_PER_DEVICE, stop), daemon=True)
            for u in uploads
        ]
        try:
            for thread in threads:
                thread.start()
            for kill in range(1, KILLS_DURING_INGESTION + 1):
                target = kill * total // (KILLS_DURING_INGESTION + 1)
                wait_for(acknowledged_at_least(uploads, target), 180, f"{target} acknowledged")
                time.sleep(rng.uniform(0.0, 0.05))  # somewhere in the stream of requests
                server.kill()
                server.start()  # same database, same port: the devices re-send by themselves
            for thread in threads:
                thread.join(timeout=180)
                assert not thread.is_alive(), [u.uploader.stats for u in uploads]
        finally:
            stop.set()
            for upload in uploads:
                upload.close()
        for device, upload in zip(devices, uploads, strict=True):
            assert upload.uploader.stats.acknowledged == CHUNKS_PER_DEVICE
            assert upload.uploader.stats.dead == 0
            assert_stored_once(clinic, device.trial_id, chunks, CHUNKS_PER_DEVICE)
        clinic.verify_audit()
    stats = [u.uploader.stats for u in uploads]
    record_figures(
        "faults.sigkill_ingestion",
        backend=settings.effective_database_url.split(":")[0].split("+")[0],
        devices=INGEST_DEVICES,
        chunks=total,
        sigkills=KILLS_DURING_INGESTION,
        requests=sum(len(u.statuses) for u in uploads),
        resends=sum(s.retries for s in stats),
        duplicates_acknowledged=sum(s.duplicates for s in stats),
        lost=0,
        duplicated=0,
    )


# ----- SIGKILL during approval ---------------------------------------------------------

APPROVAL_SETS = budget(4, 40)
KILLS_DURING_APPROVAL = budget(1, 8)


@dataclass
class Approvals:
    """Sets to approve, and what the approver was told about each."""

    clinic: Clinic
    devices: list[Provisioned]
    set_ids: list[int]
    answered: dict[int, int] = field(default_factory=dict)  # set id → status
    unanswered: list[int] = field(default_factory=list)  # in flight when the server died
    despite: dict[int, dict[str, list[str]]] = field(default_factory=dict)  # set id → its ack
    status: dict[int, str] = field(default_factory=dict)  # set id → status at the last check
    requests: int = 0

    def approve_until_cut(self, started: threading.Event) -> None:
        """Approve the sets not yet answered, in order, until the server stops answering."""
        with self.clinic.client() as http:
            for set_id in self.set_ids:
                if self.answered.get(set_id) == 200:
                    continue
                self.requests += 1
                started.set()
                try:
                    response = http.post(
                        f"{API}/threshold-sets/{set_id}/approve",
                        json={"password": PASSWORD, "meaning": "approved for use"}
                        | self.despite.get(set_id, {}),
                        headers={"If-Match": "1"},
                    )
                except httpx.TransportError:
                    self.unanswered.append(set_id)
                    return
                self.answered[set_id] = response.status_code

    def check(self) -> dict[str, int]:
        """Each set approved with one audit entry and on its device's twin, or neither."""
        counts = {"approved": 0, "proposed": 0}
        with self.clinic.client() as http:
            entries = ok(
                http.get(f"{API}/audit", params={"action": "threshold_set.approved", "limit": 1000})
            )
            audited = [int(e["entity_id"]) for e in entries]
            for device, set_id in zip(self.devices, self.set_ids, strict=True):
                row = ok(http.get(f"{API}/subjects/{device.subject_id}/threshold-sets"))[0]
                assert row["id"] == set_id
                desired = ok(http.get(f"{API}/device/state", headers=device.auth))["desired"]
                document = desired["threshold_set"]
                if row["status"] == "approved":
                    assert audited.count(set_id) == 1, (set_id, audited)
                    assert row["decided_by"] is not None, row
                    assert row["decided_at"] is not None, row
                    assert document is not None
                    assert document["threshold_set_id"] == set_id
                    assert document["version"] == 1
                else:
                    assert row["status"] == "proposed", row
                    assert set_id not in audited, (set_id, audited)
                    # A device never sees an unapproved set: it gets the signed defaults (v0).
                    assert document is not None
                    assert (document["version"], document["threshold_set_id"]) == (0, None)
                    assert self.answered.get(set_id) != 200, row  # answered 200 means approved
                counts[row["status"]] += 1
                self.status[set_id] = row["status"]
        return counts


def test_sigkill_during_approval_leaves_each_set_approved_or_untouched(
    settings: Settings,
) -> None:
    full_run_only_on_postgresql(settings)
    rng = random.Random(9)
    with running_clinic(settings) as clinic:
        devices = [
            clinic.provision(f"EW-REL-APP-{k}", f"S-REL-2{k:02d}") for k in range(APPROVAL_SETS)
        ]
        set_ids: list[int] = []
        despite: dict[int, dict[str, list[str]]] = {}
        with clinic.client() as http:
            for device in devices:
                body = {"thresholds": {"W-SD": 7.0 + 0.01 * len(set_ids)}}
                proposed = ok(
                    http.post(f"{API}/subjects/{device.subject_id}/threshold-sets", json=body)
                )
                set_ids.append(proposed["id"])
                despite[proposed["id"]] = acknowledging(proposed)
        approvals = Approvals(clinic, devices, set_ids, despite=despite)
        counts = approvals.check()
        assert counts == {"approved": 0, "proposed": APPROVAL_SETS}
        in_flight: list[str] = []  # what became of the approval in flight at each kill
        for _kill in range(KILLS_DURING_APPROVAL):
            cut_before = len(approvals.unanswered)
            started = threading.Event()
            approver = threading.Thread(target=approvals.approve_until_cut, args=(started,))
            approver.start()
            assert started.wait(60)
            time.sleep(rng.uniform(0.0, 0.6))  # an approval (password check, commit) in flight
            clinic.server.kill()
            approver.join(timeout=120)
            assert not approver.is_alive()
            clinic.server.start()
            counts = approvals.check()
            if len(approvals.unanswered) > cut_before:
                in_flight.append(approvals.status[approvals.unanswered[-1]])
        # Without faults the rest go through; the first-round answers still hold.
        approvals.approve_until_cut(threading.Event())
        assert approvals.check() == {"approved": APPROVAL_SETS, "proposed": 0}
        clinic.server.stop()
        clinic.server.verify_audit()
    record_figures(
        "faults.sigkill_approval",
        backend=settings.effective_database_url.split(":")[0].split("+")[0],
        threshold_sets=APPROVAL_SETS,
        sigkills=KILLS_DURING_APPROVAL,
        approval_requests=approvals.requests,
        in_flight_at_kill=len(approvals.unanswered),
        in_flight_then_approved=in_flight.count("approved"),
        in_flight_then_proposed=in_flight.count("proposed"),
        half_done=0,
    )


# ----- SQLite on a full or read-only disk ----------------------------------------------

DISK_MB = 16
FULL_DISK_ROUNDS = budget(1, 4)


@contextmanager
def small_disk(path: Path, size_mb: int) -> Iterator[Path]:
    """A tmpfs of ``size_mb`` mounted at ``path`` (unmounted afterwards), or a skip."""
    path.mkdir(parents=True)
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m,mode=0755", "tmpfs", str(path)],
        capture_output=True,
        text=True,
    )
    need(
        None if mounted.returncode == 0 else (mounted.stderr.strip() or "mount failed"),
        "a small disk (tmpfs)",
    )
    try:
        yield path
    finally:
        if subprocess.run(["umount", str(path)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)


def fill(disk: Path) -> Path:
    """Fill ``disk`` to the last byte with a file; returns it (delete it to free the space)."""
    filler = disk / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        for block in (1 << 20, 1 << 12, 1):
            try:
                while os.write(fd, b"\0" * block):
                    pass
            except OSError as exc:
                if exc.errno != errno.ENOSPC:
                    raise
    finally:
        os.close(fd)
    return filler


def integrity(database: Path) -> str:
    """``PRAGMA integrity_check`` of an SQLite file (``ok`` when sound)."""
    with sqlite3.connect(database) as conn:
        return str(conn.execute("PRAGMA integrity_check").fetchone()[0])


def remount(disk: Path, mode: str) -> None:
    """Remount the small disk ``ro`` or ``rw``."""
    done = subprocess.run(
        ["mount", "-o", f"remount,{mode}", str(disk)], capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr


def fill_until_refused(upload: DeviceUpload, chunks: Chunks, sent: int) -> tuple[int, Attempt]:
    """Stream on a full disk until the server refuses a chunk (the WAL may still have room)."""
    for _attempt in range(400):
        if not upload.spool.pending_count():
            upload.spool_chunk(chunks, sent)
            sent += 1
        oldest = upload.spool.oldest()
        assert oldest is not None
        attempt = upload.uploader.send(oldest)
        upload.statuses.append(attempt.status)
        if attempt.status not in (200, 201):
            return sent, attempt
    raise AssertionError("the full disk never refused a write")


def test_sqlite_on_a_full_or_read_only_disk_refuses_clearly_and_recovers(tmp_path: Path) -> None:
    chunks = Chunks.of(200)
    refusals: list[Attempt] = []
    sent = 0
    with small_disk(tmp_path / "disk", DISK_MB) as disk:
        clinic = new_clinic(Settings(data_dir=disk))
        server = clinic.server
        device = clinic.provision("EW-REL-FULL-1", "S-REL-30")
        upload = DeviceUpload.open(tmp_path / "spool.sqlite", server.url, device)
        try:
            for round_ in range(FULL_DISK_ROUNDS):
                filler = fill(disk)
                sent, refused = fill_until_refused(upload, chunks, sent)
                refusals.append(refused)
                assert refused.status == 507, refused
                assert refused.outcome is Outcome.RETRY_AFTER  # kept, sent again later
                assert "disk is full" in refused.detail, refused.detail
                assert "nothing was stored" in refused.detail, refused.detail
                with clinic.client() as http:  # any other write is refused the same way
                    body = {"code": f"S-REL-3{round_}X", "exo_model": "ewalk"}
                    made = http.post(f"{API}/subjects", json=body)
                assert made.status_code == 507, made.text
                assert server.process is not None
                assert server.process.poll() is None  # still serving
                filler.unlink()  # space again: the device's re-send is stored
                upload.drain(timeout_s=60)
            assert_stored_once(clinic, device.trial_id, chunks, sent)

            # Read-only: open files keep a file system writable, so remount it once stopped.
            server.stop()
            remount(disk, "ro")
            try:
                started = subprocess.run(
                    [EXOTUNE, "serve"], env=server.env, capture_output=True, text=True, timeout=120
                )
            finally:
                remount(disk, "rw")
            assert started.returncode == 2, started.stdout + started.stderr
            assert "cannot be written" in started.stderr, started.stderr
            assert "read-only" in started.stderr, started.stderr
            assert "Traceback" not in started.stdout + started.stderr
            server.start()
            for _more in range(4):
                upload.spool_chunk(chunks, sent)
                sent += 1
            upload.drain(timeout_s=60)
            assert_stored_once(clinic, device.trial_id, chunks, sent)
            clinic.verify_audit()
        finally:
            upload.close()
            server.stop()
        assert integrity(disk / "exotune.db") == "ok"
    record_figures(
        "faults.full_or_read_only_disk",
        backend="sqlite",
        full_disk_rounds=FULL_DISK_ROUNDS,
        read_only_starts_refused=1,
        chunks=sent,
        requests=len(upload.statuses),
        refusals=len(refusals),
        refusal_statuses=sorted({a.status or 0 for a in refusals}),
        lost=0,
        corrupted=0,
    )


# ----- PostgreSQL restarted under load -------------------------------------------------

POSTGRES_RESTARTS = budget(1, 5)


def test_postgresql_restarted_under_load_needs_no_server_restart(tmp_path: Path) -> None:
    postgres = PrivatePostgres()
    need(postgres.problem(), "a private PostgreSQL cluster")
    try:
        need(postgres.init(), "a private PostgreSQL cluster")
        postgres.start()
        settings = Settings(data_dir=tmp_path / "data", database_url=postgres.url)
        chunks = Chunks.of(CHUNKS_PER_DEVICE)
        total = INGEST_DEVICES * CHUNKS_PER_DEVICE
        with running_clinic(settings) as clinic:
            server = clinic.server
            assert server.process is not None
            pid = server.process.pid
            devices = [
                clinic.provision(f"EW-REL-PG-{k}", f"S-REL-5{k}") for k in range(INGEST_DEVICES)
            ]
            uploads = [
                DeviceUpload.open(tmp_path / f"spool-{d.serial}.sqlite", server.url, d)
                for d in devices
            ]
            stop = threading.Event()
            threads = [
                threading.Thread(
                    target=stream, args=(u, chunks, CHUNKS_PER_DEVICE, stop), daemon=True
                )
                for u in uploads
            ]
            outage_answers: list[int | None] = []
            try:
                for thread in threads:
                    thread.start()
                for restart in range(1, POSTGRES_RESTARTS + 1):
                    target = restart * total // (POSTGRES_RESTARTS + 1)
                    wait_for(
                        lambda t=target: acknowledged(uploads) >= t, 180, f"{target} acknowledged"
                    )
                    postgres.stop()
                    seen = [len(u.statuses) for u in uploads]
                    # The devices keep sending while PostgreSQL is down: clear 503s, re-sent later.
                    wait_for(answered_at_least(uploads, sum(seen) + 4), 60, "answers in the outage")
                    for upload, before in zip(uploads, seen, strict=True):
                        outage_answers += upload.statuses[before:]
                    postgres.start()
                for thread in threads:
                    thread.join(timeout=180)
                    assert not thread.is_alive(), [u.uploader.stats for u in uploads]
            finally:
                stop.set()
                for upload in uploads:
                    upload.close()
            assert set(outage_answers) == {503}, outage_answers
            for device, upload in zip(devices, uploads, strict=True):
                assert upload.uploader.stats.dead == 0
                assert 500 not in upload.statuses, upload.statuses
                assert_stored_once(clinic, device.trial_id, chunks, CHUNKS_PER_DEVICE)
            assert server.process.pid == pid
            assert server.process.poll() is None  # the same process served throughout
            with httpx.Client(base_url=server.url, timeout=30) as http:
                assert http.get("/readyz").status_code == 200
            clinic.verify_audit()
    finally:
        postgres.remove()
    record_figures(
        "faults.postgres_restart",
        backend="postgresql",
        devices=INGEST_DEVICES,
        chunks=total,
        restarts=POSTGRES_RESTARTS,
        requests=sum(len(u.statuses) for u in uploads),
        answered_503_during_outage=len(outage_answers),
        lost=0,
        duplicated=0,
    )


# ----- the MQTT broker gone ------------------------------------------------------------


BROKER_OUTAGES = budget(1, 3)


def approve(clinic: Clinic, subject_id: int, w_sd_deg: float) -> int:
    """Propose and approve a set for the subject; returns its version."""
    with clinic.client() as http:
        body = {"thresholds": {"W-SD": w_sd_deg}}
        proposed = ok(http.post(f"{API}/subjects/{subject_id}/threshold-sets", json=body))
        approved = ok(
            http.post(
                f"{API}/threshold-sets/{proposed['id']}/approve",
                json={"password": PASSWORD, "meaning": "approved for use"}
                | acknowledging(proposed),
                headers={"If-Match": str(proposed["version"])},
            )
        )
    return int(approved["version"])


def retained_version(broker: PrivateMosquitto, serial: str) -> int | None:
    """The version in the retained desired message of ``serial`` (None: no document)."""
    got: queue.Queue[bytes | bytearray] = queue.Queue()
    client = mqtt.Client(CallbackAPIVersion.VERSION2)
    client.on_message = lambda _c, _u, message: got.put(message.payload)
    client.connect("127.0.0.1", broker.port)
    client.subscribe(f"exotune/devices/{serial}/desired", qos=1)
    client.loop_start()
    try:
        desired = json.loads(got.get(timeout=20))
    finally:
        client.loop_stop()
        client.disconnect()
    document = desired.get("threshold_set")
    return None if document is None else int(document["version"])


def test_a_broker_outage_falls_back_to_long_poll_and_loses_nothing(tmp_path: Path) -> None:
    broker = PrivateMosquitto(tmp_path / "mqtt")
    need(None if broker.binary else "no mosquitto binary", "a private MQTT broker")
    broker.start()
    sim = walking_trial()
    samples = samples_of(sim, time.time())
    # The samples in 2 × outages + 1 parts: before, during and after each outage.
    parts = [k * len(samples) // (2 * BROKER_OUTAGES + 1) for k in range(2 * BROKER_OUTAGES + 2)]
    by_long_poll: list[int] = []
    events: list[str] = []
    try:
        with running_clinic(
            Settings(data_dir=tmp_path / "data"), EXOTUNE_MQTT_URL=broker.url
        ) as clinic:
            device = clinic.provision("EW-REL-MQTT-1", "S-REL-60")
            config = DeviceConfig(
                server_url=clinic.server.url,
                token=device.token,
                serial=device.serial,
                exo_model="ewalk",
                state_dir=tmp_path / "state",
                server_key=served_server_key(clinic.server.url),  # as `--server-key`
                mqtt_url=broker.url,
                chunk_s=1.0,
                long_poll_s=3.0,  # short: a held poll delays the server's SIGTERM
            )
            client = DeviceClient(
                config,
                sample_rate_hz=100.0,
                grf_reference=grf_reference(sim),
                rng=random.Random(6),
                on_event=events.append,
            )

            def holding(version: int) -> Callable[[], bool]:
                def holds() -> bool:
                    status = client.status()
                    return version in (status.applied_version, status.pending_version)

                return holds

            def retained_is(version: int) -> Callable[[], bool]:
                return lambda: retained_version(broker, device.serial) == version

            def readyz() -> dict[str, Any]:
                with httpx.Client(base_url=clinic.server.url, timeout=30) as http:
                    return dict(http.get("/readyz").json())

            client.start()
            try:
                wait_for(lambda: client.status().mqtt_problem is None, 30, "MQTT subscribed")
                wait_for(
                    lambda: (
                        client.status().streaming_trial_id == device.trial_id
                        or client.status().desired_trial_id == device.trial_id
                    ),
                    30,
                    "the trial to record",
                )
                wait_for(lambda: client.clock.offset_s is not None, 30, "the clock offset")
                version = approve(clinic, device.subject_id, 7.0)
                wait_for(holding(version), 30, f"v{version} on the device")
                for outage in range(BROKER_OUTAGES):
                    for sample in samples[parts[2 * outage] : parts[2 * outage + 1]]:
                        client.feed(sample)
                    broker.stop()
                    wait_for(lambda: client.status().mqtt_problem is not None, 30, "MQTT down")
                    wait_for(lambda: readyz().get("mqtt") == "disconnected", 30, "degraded")
                    assert readyz()["status"] == "degraded"
                    version = approve(clinic, device.subject_id, 7.5 + 0.1 * outage)
                    wait_for(holding(version), 30, f"v{version} by long-poll")
                    assert f"v{version} accepted via long-poll; applying at a safe moment" in events
                    by_long_poll.append(version)
                    for sample in samples[parts[2 * outage + 1] : parts[2 * outage + 2]]:
                        client.feed(sample)
                    broker.start()  # same port: the server and the device reconnect themselves
                    wait_for(lambda: client.status().mqtt_problem is None, 90, "MQTT back (device)")
                    wait_for(lambda: readyz().get("mqtt") == "connected", 90, "MQTT back (server)")
                    version = approve(clinic, device.subject_id, 8.0 + 0.1 * outage)
                    wait_for(holding(version), 30, f"v{version} on the device")
                    wait_for(retained_is(version), 30, "the retained message")
                for sample in samples[parts[-2] :]:
                    client.feed(sample)
                assert client.flush(120), (client.status(), events[-10:])
                status = client.status()
            finally:
                client.stop()
            assert status.dead_letters == 0
            meta = clinic.trial(device.trial_id)
            assert (meta["sample_count"], meta["missing_seqs"]) == (len(samples), []), meta
            stored = clinic.samples(device.trial_id)["thigh_angle_deg"]
            angle = np.asarray(sim.trial.thigh_angle_deg, dtype=np.float32)
            assert np.array_equal(np.asarray(stored, dtype=np.float32), angle)
            clinic.verify_audit()
    finally:
        broker.stop()
    record_figures(
        "faults.broker_outage",
        backend="sqlite",
        outages=BROKER_OUTAGES,
        sets_approved=version,
        delivered_by_long_poll_during_outage=len(by_long_poll),
        samples=len(samples),
        chunks=meta["chunk_count"],
        lost=0,
    )
