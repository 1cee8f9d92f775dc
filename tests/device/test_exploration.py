"""Single-trial (exploration) documents on the device (issue 19, item 4; device-channel §4).

The applier takes one only for the trial it records, from a start it saw, and only in time;
it applies it at a safe moment, never stores it, and reverts to the approved set at the end,
at its time limits, and (the client) when the link is lost. Against a real server too.
"""

from __future__ import annotations

import copy
import json
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from api.helpers import acknowledging
from api.test_live_server import PASSWORD
from exotune.core.sim import SimulatedTrial
from exotune.core.types import Mode, ThresholdSet, Transition
from exotune.device.applier import ExplorationStatus, OfferStatus, ThresholdApplier
from exotune.device.client import DeviceClient, DeviceConfig
from exotune.device.clock import OffsetEstimate
from exotune.device.document import DocumentRejected, document_hash, sign, verify
from exotune.device.sources import TrialSource
from exotune.device.state import StateDir

from .helpers import API, SERIAL, Clinic, grf_reference, make_document, ok, simulated, start_clinic

SUBJECT = 4
APPROVED = ThresholdSet.default("ewalk").with_values({Transition.W_SD: 6.0})
CANDIDATE = ThresholdSet.default("ewalk").with_values({Transition.W_S: 55.0, Transition.W_SD: 8.0})
T0 = 1_800_000_000.0  # server time of the trial's start in the unit tests
STARTED = "2027-01-15T08:00:00.000000Z"  # = T0


def _single(
    key: Ed25519PrivateKey,
    *,
    trial_id: int = 21,
    max_duration_s: int = 60,
    not_after: str = "2027-01-15T08:01:00.000000Z",
    issued_at: str = STARTED,
    subject_id: int = SUBJECT,
    **fields: Any,
) -> dict[str, Any]:
    scope = {
        "single_trial": {
            "grant_id": 3,
            "trial_id": trial_id,
            "session_id": 9,
            "not_after": not_after,
            "max_duration_s": max_duration_s,
        }
    }
    return make_document(
        key,
        thresholds=CANDIDATE,
        version=2,
        issued_at=issued_at,
        subject_id=subject_id,
        meaning="for one exploration trial only",
        scope=scope,
        **fields,
    )


class Clocks:
    """Fake monotonic and server clocks the test moves."""

    def __init__(self) -> None:
        self.mono = 100.0
        self.server: float | None = T0 + 1.0

    def monotonic(self) -> float:
        return self.mono

    def server_now(self) -> float | None:
        return self.server


def _applier(
    key: Ed25519PrivateKey, sim: SimulatedTrial, tmp_path: Path, clocks: Clocks
) -> ThresholdApplier:
    applier = ThresholdApplier(
        device_serial=SERIAL,
        exo_model="ewalk",
        public_key=key.public_key(),
        sample_rate_hz=100.0,
        grf_reference=grf_reference(sim),
        save_lkg=StateDir(tmp_path).save_lkg,
        monotonic=clocks.monotonic,
        server_now=clocks.server_now,
    )
    approved = make_document(
        key, thresholds=APPROVED, version=1, subject_id=SUBJECT, issued_at="2027-01-15T07:00:00Z"
    )
    assert applier.offer(approved).status is OfferStatus.PENDING
    assert applier.apply_if_idle() is not None  # no sample yet: at once
    return applier


def _feed(
    applier: ThresholdApplier,
    sim: SimulatedTrial,
    start: int,
    stop: int,
    clocks: Clocks,
    before: Callable[[int], object] | None = None,
) -> list[tuple[Mode, bool]]:
    """Feed samples [start, stop) 10 ms apart; (mode, judged by a single-trial doc) per sample."""
    t = sim.trial
    out = []
    for k in range(start, stop):
        if before is not None:
            before(k)
        clocks.mono += 0.01
        mode = applier.step(float(t.time_s[k]), float(t.thigh_angle_deg[k]), float(t.grf[k]))
        out.append((mode, applier.judged_by.single_trial))
    return out


def test_applied_at_a_safe_moment_reverted_at_the_end_never_stored(
    signing_key: Ed25519PrivateKey, tmp_path: Path
) -> None:
    sim, clocks = simulated(), Clocks()
    applier = _applier(signing_key, sim, tmp_path, clocks)
    approved_hash = applier.in_force.document_hash
    lkg_before = (tmp_path / "last-known-good.json").read_bytes()
    _feed(applier, sim, 0, 150, clocks)  # walking
    single = _single(signing_key)
    offer = applier.offer_exploration(single, recording_trial_id=21, seen_start=True)
    assert offer.status is OfferStatus.PENDING, offer.reason
    fed = _feed(applier, sim, 150, 450, clocks)
    switched = next(i for i, (_, explored) in enumerate(fed) if explored)
    held = applier.exploration
    assert held is not None
    assert held.status is ExplorationStatus.IN_FORCE
    assert fed[switched - 1][0] in (Mode.WALK, Mode.SIT)  # a safe moment, as any document
    assert applier.thresholds.values == CANDIDATE.values
    assert applier.in_force.document_hash == document_hash(single)
    assert applier.in_force.threshold_set_id == 12
    assert applier.in_force.single_trial
    assert [r.version for r in applier.history] == [1]  # the approved set stays "applied"
    assert (tmp_path / "last-known-good.json").read_bytes() == lkg_before

    applier.end_exploration("trial 21 stopped")
    fed = _feed(applier, sim, 450, 700, clocks)
    assert held.status is ExplorationStatus.ENDED
    assert held.end_reason == "trial 21 stopped"
    assert not fed[-1][1]
    assert applier.thresholds.values == APPROVED.values
    assert applier.in_force.document_hash == approved_hash
    # The same document again, or any for that trial, is refused after its end.
    again = applier.offer_exploration(single, recording_trial_id=21, seen_start=True)
    assert again.status is OfferStatus.REJECTED
    assert "has ended" in str(again.reason)


def _reason(applier: ThresholdApplier, document: Any, **kwargs: Any) -> str:
    offer = applier.offer_exploration(
        document, **{"recording_trial_id": 21, "seen_start": True} | kwargs
    )
    assert offer.status is OfferStatus.REJECTED
    assert applier.exploration is None  # nothing held
    return str(offer.reason)


def test_refused_with_a_reason(signing_key: Ed25519PrivateKey, tmp_path: Path) -> None:
    sim, clocks = simulated(), Clocks()
    applier = _applier(signing_key, sim, tmp_path, clocks)
    single = _single(signing_key)
    assert "for trial 21, and this device records 22" in _reason(
        applier, single, recording_trial_id=22
    )
    assert "did not see trial 21 start" in _reason(applier, single, seen_start=False)
    tampered = copy.deepcopy(single)
    tampered["scope"]["single_trial"]["max_duration_s"] = 900
    assert "signature does not verify" in _reason(applier, tampered)
    other_trial = copy.deepcopy(single)
    other_trial["scope"]["single_trial"]["trial_id"] = 22
    assert "signature does not verify" in _reason(applier, other_trial, recording_trial_id=22)
    other_device = _single(signing_key, serial="EW-OTHER")
    assert "not 'EW-TEST-1'" in _reason(applier, other_device)
    other_key = _single(Ed25519PrivateKey.generate())
    assert "not with this device's pinned server key" in _reason(applier, other_key)
    outside = _single(signing_key)
    outside["thresholds"]["W-S"] = 500.0
    assert "not acceptable" in _reason(applier, sign(outside, signing_key))
    unscoped = make_document(signing_key, version=2, subject_id=SUBJECT)
    assert "no single-trial scope" in _reason(applier, unscoped)
    assert "another subject" in _reason(applier, _single(signing_key, subject_id=5))
    too_long = _single(signing_key, max_duration_s=901)
    assert "max_duration_s must be an integer in [10, 900]" in _reason(applier, too_long)
    clocks.server = T0 + 61.0
    assert "not_after has passed" in _reason(applier, single)
    clocks.server = T0 + 11.0
    assert "started more than 10 s ago" in _reason(applier, single)
    clocks.server = None
    assert "server clock is not known" in _reason(applier, single)
    # Never the device's threshold set, nor last-known-good.
    with pytest.raises(DocumentRejected, match="cannot be the device's threshold set"):
        verify(single, public_key=signing_key.public_key(), device_serial=SERIAL, exo_model="ewalk")
    assert applier.offer(single).status is OfferStatus.REJECTED
    state = StateDir(tmp_path / "other")
    state.save_lkg(single)
    loaded = state.load_lkg(
        public_key=signing_key.public_key(), device_serial=SERIAL, exo_model="ewalk"
    )
    assert loaded.accepted is None
    assert "cannot be the device's threshold set" in str(loaded.problem)


@pytest.mark.parametrize(
    ("move", "reason"),
    [
        ("mono", "max_duration_s (60 s) passed"),
        ("server", "not_after passed"),
    ],
)
def test_reverted_at_its_time_limits(
    signing_key: Ed25519PrivateKey, tmp_path: Path, move: str, reason: str
) -> None:
    sim, clocks = simulated(), Clocks()
    applier = _applier(signing_key, sim, tmp_path, clocks)
    _feed(applier, sim, 0, 150, clocks)
    single = _single(signing_key)
    assert applier.offer_exploration(single, recording_trial_id=21, seen_start=True).reason is None
    _feed(applier, sim, 150, 400, clocks)
    held = applier.exploration
    assert held is not None
    assert held.status is ExplorationStatus.IN_FORCE
    if move == "mono":
        clocks.mono += 60.0  # a minute on the device's monotonic clock, server time unknown...
    else:
        clocks.server = T0 + 60.0  # ... or the server's not_after
    fed = _feed(applier, sim, 400, 700, clocks)
    assert held.status is ExplorationStatus.ENDED
    assert held.end_reason == reason
    assert not fed[-1][1]
    assert applier.thresholds.values == APPROVED.values


def test_a_revert_waits_for_a_safe_moment_one_second_at_most(
    signing_key: Ed25519PrivateKey, tmp_path: Path
) -> None:
    sim, clocks = simulated(), Clocks()
    applier = _applier(signing_key, sim, tmp_path, clocks)
    _feed(applier, sim, 0, 150, clocks)
    applier.offer_exploration(_single(signing_key), recording_trial_id=21, seen_start=True)
    _feed(applier, sim, 150, 400, clocks)
    ended: list[int] = []

    def stop_at(k: int) -> None:
        if k == 410:
            applier.end_exploration("trial 21 stopped")
        held = applier.exploration
        if not ended and held is not None and held.status is ExplorationStatus.ENDED:
            ended.append(k)

    _feed(applier, sim, 400, 700, clocks, before=stop_at)
    assert ended
    assert 410 <= ended[0] <= 410 + 101


def test_the_next_trials_document_ends_the_one_held(
    signing_key: Ed25519PrivateKey, tmp_path: Path
) -> None:
    # The answer in which trial 21 stopped was missed: the next one shows trial 22 with its
    # own single-trial document. Trial 21's candidate must not run on into trial 22.
    sim, clocks = simulated(), Clocks()
    applier = _applier(signing_key, sim, tmp_path, clocks)
    _feed(applier, sim, 0, 150, clocks)
    applier.offer_exploration(_single(signing_key), recording_trial_id=21, seen_start=True)
    _feed(applier, sim, 150, 400, clocks)
    held = applier.exploration
    assert held is not None
    assert held.status is ExplorationStatus.IN_FORCE
    applier.offer_exploration(
        _single(signing_key, trial_id=22), recording_trial_id=22, seen_start=True
    )
    assert held.end_reason == "trial 21 is no longer recording"
    fed = _feed(applier, sim, 400, 700, clocks)
    assert held.status is ExplorationStatus.ENDED
    assert not fed[-1][1]
    assert applier.thresholds.values == APPROVED.values


def _bare_client(
    key: Ed25519PrivateKey, tmp_path: Path, now: list[float]
) -> tuple[DeviceClient, dict[str, Any]]:
    """A device client that never connects, its clock known, running the approved set
    (returned with it)."""
    config = DeviceConfig(
        server_url="http://127.0.0.1:9",
        token="unused",
        serial=SERIAL,
        exo_model="ewalk",
        state_dir=tmp_path / "state",
        server_key=key.public_key(),
    )
    client = DeviceClient(
        config, sample_rate_hz=100.0, grf_reference=None, local_clock=lambda: now[0]
    )
    client.clock.seed(OffsetEstimate(0.0, 0.01, now[0], 1))
    approved = make_document(
        key, thresholds=APPROVED, version=1, subject_id=SUBJECT, issued_at="2027-01-15T07:00:00Z"
    )
    client.handle_desired(
        {"threshold_set": approved, "session_id": 9, "active_trial": None}, "test"
    )
    client.applier.apply_if_idle()
    return client, approved


def _answer(approved: Any, trial_id: int, exploration: Any) -> dict[str, Any]:
    trial = {"id": trial_id, "session_id": 9, "number": trial_id - 20}
    return {"threshold_set": approved, "session_id": 9, "active_trial": trial} | (
        {"exploration": exploration} if exploration is not None else {}
    )


@pytest.mark.parametrize("next_document", ["its own", "tampered"])
def test_a_missed_stop_ends_the_held_document_in_the_client(
    signing_key: Ed25519PrivateKey, tmp_path: Path, next_document: str
) -> None:
    now = [T0 + 1.0]
    client, approved = _bare_client(signing_key, tmp_path, now)
    try:
        client.handle_desired(_answer(approved, 21, _single(signing_key)), "test")
        client.applier.apply_if_idle()
        held = client.applier.exploration
        assert held is not None
        assert held.status is ExplorationStatus.IN_FORCE
        assert client.applier.thresholds.values == CANDIDATE.values
        now[0] += 3.0
        following = _single(signing_key, trial_id=22)
        if next_document == "tampered":
            following["thresholds"]["W-S"] = 99.0  # no longer verifies
        client.handle_desired(_answer(approved, 22, following), "test")
        client.applier.apply_if_idle()
        assert held.end_reason == "trial 21 stopped"
        assert held.status is ExplorationStatus.ENDED
        in_force = client.applier.in_force
        if next_document == "tampered":  # refused: the approved set runs
            assert client.applier.thresholds.values == APPROVED.values
            assert not in_force.single_trial
        else:  # trial 22's own document, from its start
            assert client.applier.exploration is not held
            assert in_force.single_trial
            assert in_force.document_hash == document_hash(following)
    finally:
        client.spool.close()


# ----- the client against a real server ---------------------------------------------------


@pytest.fixture(scope="module")
def explore_clinic(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """A server with exploration trials on (and self-approval, a one-clinician lab)."""
    found = start_clinic(
        tmp_path_factory.mktemp("explore") / "data",
        EXOTUNE_EXPLORATION_TRIALS="true",
        EXOTUNE_ALLOW_SELF_APPROVAL="true",
    )
    try:
        yield found
    finally:
        found.server.stop()


def _wait(condition: Callable[[], object], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.05)
    return False


def _prepare(clinic: Clinic, serial: str, code: str) -> tuple[Any, dict[str, Any], dict[str, Any]]:
    """A provisioned device (its first trial stopped), an approved and a proposed set."""
    device = clinic.provision(serial, code)
    with clinic.client() as http:
        ok(http.post(f"{API}/trials/{device.trial_id}/stop"))
        first = ok(
            http.post(
                f"{API}/subjects/{device.subject_id}/threshold-sets",
                json={"thresholds": {"W-SD": 6.0}},
            )
        )
        approved = ok(
            http.post(
                f"{API}/threshold-sets/{first['id']}/approve",
                json={"password": PASSWORD, "meaning": "approved for use"} | acknowledging(first),
                headers={"If-Match": '"1"'},
            )
        )
        proposed = ok(
            http.post(
                f"{API}/subjects/{device.subject_id}/threshold-sets",
                json={"thresholds": {"W-SD": 8.0, "W-S": 55.0}},
            )
        )
    return device, approved, proposed


def _grant(clinic: Clinic, device: Any, proposed: dict[str, Any], **body: Any) -> dict[str, Any]:
    with clinic.client() as http:
        return dict(
            ok(
                http.post(
                    f"{API}/threshold-sets/{proposed['id']}/explore",
                    json={"session_id": device.session_id, "password": PASSWORD} | body,
                    headers={"If-Match": f'"{proposed["version"]}"'},
                )
            )
        )


def _start_trial(clinic: Clinic, device: Any) -> int:
    with clinic.client() as http:
        return int(ok(http.post(f"{API}/sessions/{device.session_id}/trials"))["id"])


def _stop_trial(clinic: Clinic, trial_id: int) -> None:
    with clinic.client() as http:
        ok(http.post(f"{API}/trials/{trial_id}/stop"))


class Walker:
    """A device client fed by a simulated subject walking in real time, in a thread."""

    def __init__(self, clinic: Clinic, device: Any, state_dir: Path, **config: Any) -> None:
        self.sim = simulated()
        self.events: list[str] = []
        self.client = DeviceClient(
            DeviceConfig(
                server_url=clinic.url,
                token=device.token,
                serial=device.serial,
                exo_model="ewalk",
                state_dir=state_dir,
                server_key=clinic.server_key(),
                long_poll_s=20.0,
                **config,
            ),
            sample_rate_hz=100.0,
            grf_reference=grf_reference(self.sim),
            on_event=self.events.append,
        )
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._walk, daemon=True)

    def _walk(self) -> None:
        source = TrialSource(
            [self.sim.trial] * 20, sample_rate_hz=100.0, grf_reference=None, realtime=True
        )
        for sample in source.samples(self.stop):
            self.client.feed(sample)

    def __enter__(self) -> Walker:
        self.client.start()
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        self.client.flush(20)
        self.client.stop()

    def exploring(self) -> bool:
        return self.client.applier.in_force.single_trial


def _grant_view(clinic: Clinic, grant_id: int) -> dict[str, Any]:
    with clinic.client() as http:
        return dict(ok(http.get(f"{API}/exploration-grants/{grant_id}")))


def test_applied_at_the_trial_start_reverted_at_its_stop_reported_per_chunk(
    explore_clinic: Clinic, tmp_path: Path
) -> None:
    device, approved, proposed = _prepare(explore_clinic, "EW-EXP-1", "SIM-EXP-1")
    with Walker(explore_clinic, device, tmp_path / "state") as walker:
        client = walker.client
        assert _wait(lambda: client.applier.in_force.threshold_set_id == approved["id"], 15)
        grant = _grant(explore_clinic, device, proposed)
        trial_id = _start_trial(explore_clinic, device)
        assert _wait(walker.exploring, 15), walker.events
        assert client.applier.thresholds[Transition.W_S] == 55.0
        assert _wait(
            lambda: (client.report_body()["exploration"] or {}).get("status") == "in_force", 5
        )
        time.sleep(1.0)  # a second of samples under the candidate
        _stop_trial(explore_clinic, trial_id)
        assert _wait(lambda: not walker.exploring(), 10), walker.events
        assert (
            client.applier.thresholds[Transition.W_S]
            == ThresholdSet.default("ewalk")[Transition.W_S]
        )
        assert client.applier.in_force.threshold_set_id == approved["id"]
        assert client.flush(20)
    view = _grant_view(explore_clinic, grant["id"])
    assert view["status"] == "done"
    assert view["chunks"]["exploration"] >= 5
    assert view["chunks"]["unreported"] == 0
    with explore_clinic.client() as http:
        listed = ok(http.get(f"{API}/devices"))
    mine = next(d for d in listed if d["serial"] == device.serial)
    assert mine["applied_version"] == approved["version"]  # the approved set, never the candidate
    assert any("single-trial document of trial" in e for e in walker.events)
    with httpx.Client(base_url=explore_clinic.url, timeout=30) as http:
        twin = ok(
            http.get(f"{API}/device/state", headers={"Authorization": f"Bearer {device.token}"})
        )
    reported = twin["reported"]["exploration"]
    assert reported["trial_id"] == trial_id
    assert reported["threshold_set_id"] == proposed["id"]
    assert reported["document_hash"] == view["document_hash"]
    assert (reported["status"], reported["end_reason"]) == ("ended", f"trial {trial_id} stopped")
    assert reported["applied_at"] is not None
    assert twin["reported"]["applied_document_hash"] != view["document_hash"]


def test_reverted_when_the_link_is_lost(explore_clinic: Clinic, tmp_path: Path) -> None:
    device, approved, proposed = _prepare(explore_clinic, "EW-EXP-2", "SIM-EXP-2")
    with Walker(
        explore_clinic, device, tmp_path / "state", exploration_link_timeout_s=2.0
    ) as walker:
        client = walker.client
        assert _wait(lambda: client.applier.in_force.threshold_set_id == approved["id"], 15)
        _grant(explore_clinic, device, proposed)
        trial_id = _start_trial(explore_clinic, device)
        assert _wait(walker.exploring, 15), walker.events
        explore_clinic.server.freeze()  # the server stops answering: a dead link
        try:
            assert _wait(lambda: not walker.exploring(), 10), walker.events
            held = client.applier.exploration
            assert held is not None
            assert str(held.end_reason).startswith("link lost")
        finally:
            explore_clinic.server.thaw()
        # The link is back and the server still serves the document: it is not taken again.
        assert _wait(lambda: client.status().server_problem is None, 30)
        time.sleep(1.0)
        assert not walker.exploring()
        assert client.applier.in_force.threshold_set_id == approved["id"]
        _stop_trial(explore_clinic, trial_id)


def test_after_a_restart_the_approved_set_runs(explore_clinic: Clinic, tmp_path: Path) -> None:
    device, approved, proposed = _prepare(explore_clinic, "EW-EXP-3", "SIM-EXP-3")
    state = tmp_path / "state"
    with Walker(explore_clinic, device, state) as walker:
        assert _wait(lambda: walker.client.applier.in_force.threshold_set_id == approved["id"], 15)
        _grant(explore_clinic, device, proposed)
        trial_id = _start_trial(explore_clinic, device)
        assert _wait(walker.exploring, 15), walker.events
    assert (
        json.loads((state / "last-known-good.json").read_text())["threshold_set_id"]
        == (approved["id"])
    )
    with Walker(explore_clinic, device, state) as again:  # the trial records on
        client = again.client
        assert _wait(lambda: client.applier.last_rejection is not None, 15), again.events
        assert "did not see trial" in client.applier.last_rejection.reason
        assert not again.exploring()
        assert client.applier.in_force.threshold_set_id == approved["id"]
    _stop_trial(explore_clinic, trial_id)
    with httpx.Client(base_url=explore_clinic.url, timeout=30) as http:
        assert http.get("/readyz").status_code == 200


def _end_by(clinic: Clinic, how: str, device: Any, grant: dict[str, Any]) -> int | None:
    """End the grant in force the way ``how`` says; the set approved by it, if any."""
    with clinic.client() as http:
        if how == "revoke":
            ok(http.post(f"{API}/exploration-grants/{grant['id']}/revoke"))
        elif how == "reject":
            ok(
                http.post(
                    f"{API}/threshold-sets/{grant['threshold_set_id']}/reject",
                    json={"reason": "not this candidate"},
                )
            )
        else:
            other = ok(
                http.post(
                    f"{API}/subjects/{device.subject_id}/threshold-sets",
                    json={"thresholds": {"W-SD": 7.0}},
                )
            )
            ok(
                http.post(
                    f"{API}/threshold-sets/{other['id']}/approve",
                    json={"password": PASSWORD, "meaning": "approved for use"}
                    | acknowledging(other),
                    headers={"If-Match": f'"{other["version"]}"'},
                )
            )
            return int(other["id"])
    return None


@pytest.mark.parametrize(
    ("how", "status", "reason"),
    [
        ("revoke", "revoked", "revoked by "),
        ("reject", "revoked", "threshold set rejected"),
        ("approve another", "expired", "the approved set changed"),
    ],
)
def test_reverted_when_revoked_rejected_or_another_set_approved(
    explore_clinic: Clinic, tmp_path: Path, how: str, status: str, reason: str
) -> None:
    """The trial records on; the device goes back to the approved set, within one bound."""
    n = ["revoke", "reject", "approve another"].index(how) + 1
    device, approved, proposed = _prepare(explore_clinic, f"EW-EXP-END-{n}", f"SIM-END-{n}")
    with Walker(explore_clinic, device, tmp_path / "state") as walker:
        client = walker.client
        assert _wait(lambda: client.applier.in_force.threshold_set_id == approved["id"], 15)
        grant = _grant(explore_clinic, device, proposed, max_duration_s=120)
        trial_id = _start_trial(explore_clinic, device)
        assert _wait(walker.exploring, 15), walker.events
        assert client.applier.thresholds[Transition.W_S] == 55.0
        now_approved = _end_by(explore_clinic, how, device, grant) or approved["id"]
        assert _wait(lambda: not walker.exploring(), 10), walker.events  # as on the trial's stop
        assert _wait(lambda: client.applier.in_force.threshold_set_id == now_approved, 10)
        assert (
            client.applier.thresholds[Transition.W_S]
            == ThresholdSet.default("ewalk")[Transition.W_S]
        )
        held = client.applier.exploration
        assert held is not None
        assert held.end_reason == "the server no longer serves it (revoked, or its time is up)"
        assert client.status().desired_trial_id == trial_id  # the trial still records
        view = _grant_view(explore_clinic, grant["id"])
        assert view["status"] == status
        assert str(view["end_reason"]).startswith(reason)
        _stop_trial(explore_clinic, trial_id)
        assert client.flush(20)
    assert _grant_view(explore_clinic, grant["id"])["status"] == status  # the stop changes nothing
