"""Spool and uploader against a real server that is killed mid-stream, with a client reboot.

Every chunk must end up stored exactly once: the spool keeps what was not acknowledged,
the server recognizes a re-send of a chunk it had committed (200), and the seq numbering
continues across the client's restart.
"""

from __future__ import annotations

import random
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from exotune.device.chunks import CONTENT_TYPE, encode_exo1
from exotune.device.client import DeviceClient, DeviceConfig
from exotune.device.sources import Sample
from exotune.device.spool import Spool
from exotune.device.streamer import StreamUploader
from exotune.device.uploader import Outcome, Uploader

from .helpers import API, Clinic, grf_reference, ok, samples_of, simulated, start_clinic

CLOCK_ERROR_S = 2.0  # the device's own clock runs this far ahead of the server's


def _wait(condition: object, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():  # type: ignore[operator]
            return True
        time.sleep(0.02)
    return False


def _client(config: DeviceConfig, reference: float, events: list[str]) -> DeviceClient:
    return DeviceClient(
        config,
        sample_rate_hz=100.0,
        grf_reference=reference,
        local_clock=lambda: time.time() + CLOCK_ERROR_S,
        rng=random.Random(0),
        on_event=events.append,
    )


def _feed(client: DeviceClient, samples: list[Sample]) -> list[str]:
    return [client.feed(s).value for s in samples]


@pytest.mark.parametrize("transport", ["stream", "put"])
def test_kill_the_server_mid_stream_and_reboot_the_device(tmp_path: Path, transport: str) -> None:
    clinic = start_clinic(tmp_path / "data")
    try:
        device = clinic.provision("EW-KILL-1", "SIM-KILL-1")
        sim = simulated()
        samples = samples_of(sim, time.time() + CLOCK_ERROR_S)
        first, second = len(samples) // 3, 2 * len(samples) // 3
        config = DeviceConfig(
            server_url=clinic.url,
            token=device.token,
            serial=device.serial,
            exo_model="ewalk",
            state_dir=tmp_path / "device",
            chunk_s=0.5,
            long_poll_s=3.0,
            upload_transport=transport,
        )
        events: list[str] = []
        client = _client(config, grf_reference(sim), events).start()
        assert isinstance(client.uploader, StreamUploader) == (transport == "stream")
        assert _wait(lambda: client.status().desired_trial_id == device.trial_id, 10), events
        assert client.clock.offset_s is not None
        assert abs(client.clock.offset_s + CLOCK_ERROR_S) < 0.05

        modes = _feed(client, samples[:first])  # a backlog of ~40 chunks in the spool
        assert _wait(lambda: client.uploader.stats.acknowledged >= 10, 15), events
        assert client.spool.pending_count() > 0  # mid-stream
        clinic.server.kill()
        modes += _feed(client, samples[first:second])  # the server is gone: spooled
        client.stop()  # the device reboots; its spool stays
        spooled_at_reboot = Spool(config.state_dir / "spool.sqlite")
        waiting = spooled_at_reboot.pending_count()
        spooled_at_reboot.close()
        assert waiting > 0

        client = _client(config, grf_reference(sim), events).start()
        # The server is still down: the client goes on with the trial it remembered.
        assert client.status().desired_trial_id == device.trial_id
        modes += _feed(client, samples[second:])
        clinic.server.start()
        assert client.flush(60), (client.status(), events[-10:])
        stats = client.uploader.stats
        client.stop()
        assert client.discarded_samples == 0

        with clinic.client() as http:
            trial = ok(http.get(f"{API}/trials/{device.trial_id}"))
            stored = ok(http.get(f"{API}/trials/{device.trial_id}/samples"))
        n = len(samples)
        per = 50  # samples per chunk
        # one client's chunks run on across the kill; the reboot cuts a partial one
        expected_chunks = -(-second // per) + -(-(n - second) // per)
        assert trial["sample_count"] == n
        assert trial["chunk_count"] == expected_chunks
        assert trial["missing_seqs"] == []
        assert trial["received_seqs"] == [{"first": 0, "last": expected_chunks - 1}]
        assert stored["n_samples"] == n
        assert stored["fsm_mode"] == modes
        angle = np.asarray(sim.trial.thigh_angle_deg, dtype=np.float32)
        assert np.array_equal(np.asarray(stored["thigh_angle_deg"], dtype=np.float32), angle)
        grf = np.asarray(sim.trial.grf, dtype=np.float32)
        assert np.array_equal(np.asarray(stored["grf"], dtype=np.float32), grf)
        # stamped in server time: the device's 2 s clock error is gone
        local = np.array([s.local_time_s for s in samples])
        assert np.allclose(stored["time_s"], local - CLOCK_ERROR_S, atol=0.05)
        assert stats.dead == 0
        assert any("unreachable" in e for e in events)
        streamed = any("streaming chunks over ws://" in e for e in events)
        assert streamed == (transport == "stream"), events
    finally:
        clinic.server.stop()


def test_a_thirty_second_network_drop_loses_nothing(tmp_path: Path) -> None:
    # SIGSTOP, unlike a kill, leaves the sockets open: requests hang until they time out,
    # which is what a Wi-Fi drop looks like to the device.
    clinic = start_clinic(tmp_path / "data")
    try:
        device = clinic.provision("EW-DROP-1", "SIM-DROP-1")
        sim = simulated()
        samples = samples_of(sim, time.time() + CLOCK_ERROR_S)
        half = len(samples) // 2
        config = DeviceConfig(
            server_url=clinic.url,
            token=device.token,
            serial=device.serial,
            exo_model="ewalk",
            state_dir=tmp_path / "device",
            chunk_s=0.5,
            long_poll_s=3.0,
        )
        events: list[str] = []
        client = _client(config, grf_reference(sim), events).start()
        assert _wait(lambda: client.status().desired_trial_id == device.trial_id, 10), events
        modes = _feed(client, samples[:half])
        assert _wait(lambda: client.uploader.stats.acknowledged >= 5, 15), events
        clinic.server.freeze()
        try:
            modes += _feed(client, samples[half:])
            time.sleep(30)
        finally:
            clinic.server.thaw()
        assert client.flush(60), (client.status(), events[-10:])
        stats = client.uploader.stats
        client.stop()

        with clinic.client() as http:
            trial = ok(http.get(f"{API}/trials/{device.trial_id}"))
            stored = ok(http.get(f"{API}/trials/{device.trial_id}/samples"))
        assert trial["sample_count"] == len(samples)
        assert trial["missing_seqs"] == []
        assert stored["fsm_mode"] == modes
        angle = np.asarray(sim.trial.thigh_angle_deg, dtype=np.float32)
        assert np.array_equal(np.asarray(stored["thigh_angle_deg"], dtype=np.float32), angle)
        assert stats.dead == 0
    finally:
        clinic.server.thaw()
        clinic.server.stop()


def test_refused_chunks_go_to_the_dead_letter_table_with_the_reason(
    clinic: Clinic, tmp_path: Path
) -> None:
    device = clinic.provision("EW-DEAD-1", "SIM-DEAD-1")
    auth = {"Authorization": f"Bearer {device.token}"}

    def body(rate: float, t0: float = 1.0) -> bytes:
        return encode_exo1(t0_s=t0, sample_rate_hz=rate, thigh_angle_deg=[5.0], grf=[1.0])

    with (
        Spool(tmp_path / "spool.sqlite") as spool,
        httpx.Client(base_url=clinic.url, headers=auth, timeout=10) as http,
    ):
        uploader = Uploader(http, spool, sleep=lambda _s: None)
        for payload in (body(100.0), body(100.0), body(50.0)):  # seq 0, 1, then a wrong rate
            spool.append(device.trial_id, payload, content_type=CONTENT_TYPE, n_samples=1)
        outcomes = [uploader.run_once() for _ in range(3)]
        assert [a.outcome for a in outcomes if a] == [Outcome.ACKNOWLEDGED] * 2 + [Outcome.DEAD]
        with clinic.client() as admin:
            ok(admin.post(f"{API}/trials/{device.trial_id}/stop"))
        spool.append(device.trial_id, body(100.0, 2.0), content_type=CONTENT_TYPE, n_samples=1)
        late = uploader.run_once()
        assert late is not None
        assert late.outcome is Outcome.DEAD
        assert spool.pending_count() == 0
        dead = spool.dead_letters()
        assert [(d.seq, d.status) for d in dead] == [(2, 422), (3, 409)]
        assert "sample_rate_hz" in dead[0].detail or "rate" in dead[0].detail
        assert "stopped" in dead[1].detail
        assert spool.dead_letter_count() == 2  # what the device reports (dead_letter_chunks)
