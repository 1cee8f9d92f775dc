"""The device client against a real ``exotune serve`` process: clock, twin, approval → applied."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from api.helpers import acknowledging
from api.test_live_server import PASSWORD
from exotune.core.types import Mode, Transition
from exotune.device.client import NOT_CONTACTED, DeviceClient, DeviceConfig
from exotune.device.clock import ServerClock
from exotune.device.sources import TrialSource

from .helpers import API, Clinic, grf_reference, ok, simulated

TWIN = Path(__file__).parents[2] / "backend/exotune/server/api/twin.py"
needs_twin = pytest.mark.skipif(
    not TWIN.exists(), reason="needs the server twin (GET /api/v1/device/state)"
)


def test_clock_offset_with_a_five_second_error(clinic: Clinic) -> None:
    with httpx.Client(base_url=clinic.url, timeout=5) as http:
        clock = ServerClock(http, local_clock=lambda: time.time() + 5.0, rounds=8)
        estimate = clock.estimate()
    assert estimate.exchanges == 8
    assert abs(estimate.offset_s - -5.0) < 0.050
    assert estimate.error_bound_s < 0.050
    assert abs(clock.now() - time.time()) < 0.050  # server time, whatever the local error


def _approve(clinic: Clinic, subject_id: int, **values: float) -> dict[str, object]:
    with clinic.client() as http:
        proposed = ok(
            http.post(f"{API}/subjects/{subject_id}/threshold-sets", json={"thresholds": values})
        )
        listed = http.get(f"{API}/subjects/{subject_id}/threshold-sets")
        approved = ok(
            http.post(
                f"{API}/threshold-sets/{proposed['id']}/approve",
                json={"password": PASSWORD, "meaning": "approved for use"}
                | acknowledging(proposed),
                headers={"If-Match": listed.headers["ETag"]},
            )
        )
    return dict(approved)


def _wait(condition: object, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():  # type: ignore[operator]
            return True
        time.sleep(0.05)
    return False


@needs_twin
def test_an_approved_set_reaches_a_walking_device_by_long_poll(
    clinic: Clinic, tmp_path: Path
) -> None:
    device = clinic.provision("EW-LIVE-1", "SIM-LIVE-1")
    sim = simulated()
    events: list[str] = []
    client = DeviceClient(
        DeviceConfig(
            server_url=clinic.url,
            token=device.token,
            serial=device.serial,
            exo_model="ewalk",
            state_dir=tmp_path / "state",
            server_key=clinic.server_key(),  # provisioned (`--server-key`)
            long_poll_s=20.0,  # so an answer within seconds proves the server woke it
        ),
        sample_rate_hz=100.0,
        grf_reference=grf_reference(sim),
        on_event=events.append,
    )
    source = TrialSource([sim.trial], sample_rate_hz=100.0, grf_reference=None, realtime=True)
    stop = threading.Event()
    modes: list[Mode] = []

    def walk() -> None:
        for sample in source.samples(stop):
            modes.append(client.feed(sample))

    walker = threading.Thread(target=walk, daemon=True)
    client.start()
    try:
        assert _wait(lambda: client.status().desired_trial_id == device.trial_id, 10), events
        assert client.clock.offset_s is not None
        walker.start()
        assert _wait(lambda: len(modes) > 150, 10)  # walking, the long-poll waiting

        def running(version: int) -> bool:
            applied = client.applier.applied
            return applied is not None and applied.version == version

        # Nothing approved yet: the subject's signed Table I defaults (version 0) are in force.
        assert _wait(lambda: running(0), 10), events
        approved = _approve(clinic, device.subject_id, **{"W-SD": 7.5})
        approved_at = time.monotonic()
        assert _wait(lambda: running(approved["version"]), 10), events
        latency_s = time.monotonic() - approved_at
        assert latency_s < 10  # generous: long-poll plus the next safe moment
        record = client.applier.history[-1]
        assert record.version == approved["version"]
        assert record.mode in (Mode.WALK, Mode.SIT)
        assert client.applier.thresholds[Transition.W_SD] == 7.5
        assert (client.state.lkg_path).exists()

        def in_sync() -> bool:
            with clinic.client() as http:
                listed = ok(http.get(f"{API}/devices"))
            mine = next(d for d in listed if d["serial"] == device.serial)
            return bool(mine["in_sync"] and mine["applied_version"] == approved["version"])

        assert _wait(in_sync, 10), events  # reported: the server shows desired = applied
    finally:
        stop.set()
        if walker.is_alive():
            walker.join(timeout=5)
        client.flush(20)
        client.stop()
    with clinic.client() as http:
        # Stopping the trial changes the twin: the server answers the poll still held
        # by the stopped client, whose thread then ends.
        ok(http.post(f"{API}/trials/{device.trial_id}/stop"))
        trial = ok(http.get(f"{API}/trials/{device.trial_id}"))
        samples = ok(http.get(f"{API}/trials/{device.trial_id}/samples"))
    assert trial["missing_seqs"] == []
    assert trial["sample_count"] == len(modes)
    assert samples["fsm_mode"] == [m.value for m in modes]
    assert np.allclose(samples["thigh_angle_deg"], sim.trial.thigh_angle_deg[: len(modes)], 1e-6)


@needs_twin
def test_a_restarted_device_runs_on_last_known_good_while_the_server_is_away(
    clinic: Clinic, tmp_path: Path
) -> None:
    device = clinic.provision("EW-LIVE-2", "SIM-LIVE-2")
    approved = _approve(clinic, device.subject_id, **{"SD-W": 8.0})
    config = DeviceConfig(
        server_url=clinic.url,
        token=device.token,
        serial=device.serial,
        exo_model="ewalk",
        state_dir=tmp_path / "state",
        trust_on_first_use=True,  # asked for: the first start pins the key the server presents
        long_poll_s=3.0,
    )
    first: list[str] = []
    with DeviceClient(
        config, sample_rate_hz=100.0, grf_reference=700.0, on_event=first.append
    ) as client:
        assert _wait(lambda: client.applier.applied is not None, 10), first  # idle: at once
    # Reboot with the server unreachable: the pinned key and last-known-good suffice.
    away = DeviceConfig(
        **{**config.__dict__, "server_url": "http://127.0.0.1:9", "trust_on_first_use": False}
    )
    events: list[str] = []
    client = DeviceClient(away, sample_rate_hz=100.0, grf_reference=700.0, on_event=events.append)
    with client:
        assert client.applier.applied is not None
        assert client.applier.applied.version == approved["version"]
        assert client.applier.thresholds[Transition.SD_W] == 8.0
        assert _wait(lambda: client.status().server_problem not in (None, NOT_CONTACTED), 5)
        assert client.status().desired_trial_id == device.trial_id  # remembered
    assert any("unreachable" in e for e in events)


@needs_twin
def test_without_a_provisioned_key_nothing_is_applied_unless_first_use_is_trusted(
    clinic: Clinic, tmp_path: Path
) -> None:
    """Issue 17 #9: a device never pins whatever key answers first unless told to."""
    device = clinic.provision("EW-LIVE-3", "SIM-LIVE-3")
    _approve(clinic, device.subject_id, **{"SD-W": 8.0})
    config = DeviceConfig(
        server_url=clinic.url,
        token=device.token,
        serial=device.serial,
        exo_model="ewalk",
        state_dir=tmp_path / "state",
        long_poll_s=3.0,
    )
    events: list[str] = []
    with DeviceClient(
        config, sample_rate_hz=100.0, grf_reference=700.0, on_event=events.append
    ) as client:
        # The twin's signed document arrives and is refused for want of a key.
        refused = lambda: "no server key" in (client.status().last_rejection or "")  # noqa: E731
        assert _wait(refused, 10), events
        assert client.applier.applied is None
        assert client.applier.public_key is None
    assert not (tmp_path / "state" / "server-key.pem").exists()
    assert sum("no server key is provisioned or pinned" in e for e in events) == 1
