"""A pending document is applied only at a safe moment, and the FSM then runs on it exactly."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from exotune.core.events import EventStream, detect_events
from exotune.core.fsm import OnlineRecognizer, replay
from exotune.core.sim import SimulatedTrial
from exotune.core.types import DetectorConfig, Mode, ThresholdSet, Transition
from exotune.device.applier import Applied, OfferStatus, ThresholdApplier
from exotune.device.document import DocumentRejected, verify
from exotune.device.state import StateDir

from .helpers import SERIAL, grf_reference, make_document, simulated

# W-S above this subject's ICF-3 at sitting down (47.5 deg/s): the FSM misses the sit with
# it, so the switch visibly changes the output; W-SD moved within the walk/descent gap.
NEW = ThresholdSet.default("ewalk").with_values({Transition.W_S: 55.0, Transition.W_SD: 6.0})


def _applier(key: Ed25519PrivateKey, sim: SimulatedTrial, tmp_path: Path) -> ThresholdApplier:
    return ThresholdApplier(
        device_serial=SERIAL,
        exo_model="ewalk",
        public_key=key.public_key(),
        sample_rate_hz=100.0,
        grf_reference=grf_reference(sim),
        save_lkg=StateDir(tmp_path).save_lkg,
    )


def _run(
    applier: ThresholdApplier, sim: SimulatedTrial, offers: dict[int, dict[str, object]]
) -> list[Mode]:
    """Feed the trial; offer ``offers[k]`` just before sample k; return the mode per sample."""
    t = sim.trial
    modes = []
    for k, (ts, a, g) in enumerate(zip(t.time_s, t.thigh_angle_deg, t.grf, strict=True)):
        if k in offers:
            assert applier.offer(offers[k]).status is OfferStatus.PENDING
        modes.append(applier.step(float(ts), float(a), float(g)))
    return modes


def _swings(sim: SimulatedTrial) -> list[tuple[float, float]]:
    """(toe-off, heel strike) of every physical swing of the instrumented leg."""
    return list(zip(sim.truth.toe_offs_s.tolist(), sim.truth.heel_strikes_s.tolist(), strict=True))


def _mid_swing_sample(sim: SimulatedTrial, n: int = 2) -> int:
    """The sample in the middle of the n-th swing of the first walk."""
    toe_off, strike = _swings(sim)[n]
    return int(np.searchsorted(sim.trial.time_s, (toe_off + strike) / 2))


def _assert_safe_switch(sim: SimulatedTrial, record: Applied, modes: list[Mode]) -> None:
    """The switch happened after sample ``index − 1``: in walk out of any swing, or in sit."""
    last_old = record.sample_index - 1
    at_s = float(sim.trial.time_s[last_old])
    assert modes[last_old] is record.mode
    assert record.mode in (Mode.WALK, Mode.SIT)
    if record.mode is Mode.WALK:
        inside = [a < at_s < b for a, b in _swings(sim)]
        assert not any(inside), f"applied at {at_s:.2f} s, inside a swing"


def _events_from(events: EventStream, start: int) -> EventStream:
    keep = events.index >= start
    return EventStream(
        index=events.index[keep],
        time_s=events.time_s[keep],
        kind=events.kind[keep],
        value=events.value[keep],
        angle_deg=events.angle_deg[keep],
        n_samples=events.n_samples,
        grf_reference=events.grf_reference,
    )


def test_same_detectors_switch_thresholds_at_stance_and_match_the_replay(
    signing_key: Ed25519PrivateKey, tmp_path: Path
) -> None:
    sim = simulated()
    applier = _applier(signing_key, sim, tmp_path)
    offered_at = _mid_swing_sample(sim)
    modes = _run(applier, sim, {offered_at: make_document(signing_key, thresholds=NEW)})

    (record,) = applier.history
    assert record.sample_index > offered_at  # not applied mid-swing, where it arrived
    assert not record.new_recognizer
    _assert_safe_switch(sim, record, modes)
    assert record.sample_index - offered_at < 100  # the next stance, within a second

    # Oracle: the offline detectors, the FSM on the old thresholds up to the switch and on
    # the new ones from there (the detectors never depend on thresholds).
    reference = grf_reference(sim)
    cfg = DetectorConfig(grf_reference=reference)
    events = detect_events(sim.trial, NEW.thr_band_deg, cfg)
    old = replay(events, ThresholdSet.default("ewalk")).mode_per_sample()
    s = record.sample_index
    after = replay(_events_from(events, s), NEW, initial=record.mode).mode_per_sample()
    codes = np.array([m.code for m in modes], dtype=np.int8)
    assert np.array_equal(codes[:s], old[:s])
    assert np.array_equal(codes[s:], after[s:])
    assert not np.array_equal(codes[s:], old[s:])  # the new thresholds made a difference


def test_other_detector_settings_start_a_new_recognizer_at_the_safe_moment(
    signing_key: Ed25519PrivateKey, tmp_path: Path
) -> None:
    sim = simulated()
    applier = _applier(signing_key, sim, tmp_path)
    detector = replace(DetectorConfig(), mhf_refractory_s=0.35, thr_hysteresis_deg=3.0)
    new = replace(NEW, detector=detector)
    offered_at = _mid_swing_sample(sim, 3)
    modes = _run(applier, sim, {offered_at: make_document(signing_key, thresholds=new)})

    (record,) = applier.history
    assert record.new_recognizer
    assert record.sample_index > offered_at
    _assert_safe_switch(sim, record, modes)
    # From the switch on, the modes are those of a fresh recognizer with the new settings
    # started at that sample in the mode the FSM was in.
    s = record.sample_index
    fresh = OnlineRecognizer(
        replace(new, detector=replace(detector, grf_reference=grf_reference(sim))),
        100.0,
        initial=record.mode,
    )
    t = sim.trial
    expected = [
        fresh.step(float(ts), float(a), float(g))
        for ts, a, g in zip(t.time_s[s:], t.thigh_angle_deg[s:], t.grf[s:], strict=True)
    ]
    assert modes[s:] == expected
    assert applier.recognizer.thresholds.detector.mhf_refractory_s == 0.35


def _first(modes: list[Mode], mode: Mode) -> int:
    return next(k for k, m in enumerate(modes) if m is mode)


def test_sitting_is_a_safe_moment(signing_key: Ed25519PrivateKey, tmp_path: Path) -> None:
    sim = simulated()
    baseline = _run(_applier(signing_key, sim, tmp_path / "a"), sim, {})
    sat_down = _first(baseline, Mode.SIT)
    applier = _applier(signing_key, sim, tmp_path / "b")
    modes = _run(applier, sim, {sat_down + 1: make_document(signing_key, thresholds=NEW)})
    (record,) = applier.history
    assert record.mode is Mode.SIT
    _assert_safe_switch(sim, record, modes)
    angle = sim.trial.thigh_angle_deg[record.sample_index - 1]
    assert angle > NEW.thr_band_deg[1]  # seated, not on the way up


def test_never_on_the_stairs(signing_key: Ed25519PrivateKey, tmp_path: Path) -> None:
    sim = simulated()
    baseline = _run(_applier(signing_key, sim, tmp_path / "a"), sim, {})
    on_stairs = _first(baseline, Mode.STAIR_ASCENT)
    back = on_stairs + baseline[on_stairs:].index(Mode.WALK)
    applier = _applier(signing_key, sim, tmp_path / "b")
    modes = _run(applier, sim, {on_stairs + 5: make_document(signing_key, thresholds=NEW)})
    (record,) = applier.history
    assert record.sample_index > back  # waited for the FSM to return to walk
    assert record.mode is Mode.WALK
    _assert_safe_switch(sim, record, modes)


def test_without_samples_it_applies_when_idle(signing_key: Ed25519PrivateKey) -> None:
    sim = simulated()
    now = [100.0]
    applier = ThresholdApplier(
        device_serial=SERIAL,
        exo_model="ewalk",
        public_key=signing_key.public_key(),
        sample_rate_hz=100.0,
        grf_reference=grf_reference(sim),
        monotonic=lambda: now[0],
    )
    applier.offer(make_document(signing_key, thresholds=NEW))
    now[0] += 1.5  # no sensor sample ever: nothing can be under way
    record = applier.apply_if_idle()
    assert record is not None
    assert record.version == 1
    assert applier.thresholds == replace(
        NEW, detector=DetectorConfig(grf_reference=grf_reference(sim))
    )


def test_a_stream_stalled_mid_swing_waits_for_a_safe_moment(
    signing_key: Ed25519PrivateKey,
) -> None:
    sim = simulated()
    now = [100.0]
    applier = ThresholdApplier(
        device_serial=SERIAL,
        exo_model="ewalk",
        public_key=signing_key.public_key(),
        sample_rate_hz=100.0,
        grf_reference=grf_reference(sim),
        monotonic=lambda: now[0],
    )
    t = sim.trial
    k = _mid_swing_sample(sim)
    for ts, a, g in zip(t.time_s[:k], t.thigh_angle_deg[:k], t.grf[:k], strict=True):
        applier.step(float(ts), float(a), float(g))
    applier.offer(make_document(signing_key, thresholds=NEW))
    assert applier.apply_if_idle() is None  # samples are flowing: wait for a safe moment
    now[0] += 1.5  # the sample thread stalled mid-swing (slow disk, busy CPU)
    assert applier.apply_if_idle() is None  # still mid-step: not now
    applied_at = None
    for i in range(k, len(t.time_s)):
        applier.step(float(t.time_s[i]), float(t.thigh_angle_deg[i]), float(t.grf[i]))
        if applier.applied is not None:
            applied_at = i
            break
    assert applied_at is not None  # applied once the stream resumed, at a safe moment
    assert float(t.grf[applied_at]) > 0  # the foot is loaded (stance), not in the air


@pytest.mark.parametrize(
    ("kwargs", "status", "reason"),
    [
        ({"version": 2}, OfferStatus.PENDING, None),
        ({"version": 1, "issued_at": "2026-12-15T08:00:00Z"}, OfferStatus.PENDING, None),
        (
            {"version": 1, "thresholds": NEW, "issued_at": "2026-12-15T08:00:00Z"},
            OfferStatus.REJECTED,
            "version 1 is already held with other thresholds",
        ),
        (
            {"version": 1, "subject_code": "SIM-009", "issued_at": "2026-12-15T08:00:00Z"},
            OfferStatus.PENDING,
            None,
        ),
        (
            {"version": 9, "subject_code": "SIM-009", "issued_at": "2026-12-01T08:00:00Z"},
            OfferStatus.REJECTED,
            "not after the held one",
        ),
    ],
    ids=["newer", "re-issued", "same-version-changed", "next-subject", "old-other-subject"],
)
def test_ordering(
    signing_key: Ed25519PrivateKey,
    tmp_path: Path,
    kwargs: dict[str, object],
    status: OfferStatus,
    reason: str | None,
) -> None:
    sim = simulated()
    applier = _applier(signing_key, sim, tmp_path)
    applier.offer(make_document(signing_key, version=1))
    applier.apply_if_idle()
    offer = applier.offer(make_document(signing_key, **kwargs))  # type: ignore[arg-type]
    assert offer.status is status
    if reason is not None:
        assert offer.reason is not None
        assert reason in offer.reason


LATER = "2026-12-15T08:00:00Z"
EARLIER = "2026-12-01T08:00:00Z"


@pytest.mark.parametrize(
    ("held", "new", "status", "reason"),
    [
        # H1: subject 4 (SIM-004, v2) held; subject 2 renamed to SIM-004 gets the device (v1)
        ({"subject_id": 4, "version": 2}, {"subject_id": 2, "version": 1, "issued_at": LATER},
         OfferStatus.PENDING, None),
        # ... and subject 4's old document, replayed afterwards, is another subject's, older
        ({"subject_id": 2, "version": 1, "issued_at": LATER}, {"subject_id": 4, "version": 2},
         OfferStatus.REJECTED, "not after the held one"),
        # a rename: the same subject under another code, re-issued later
        ({"subject_id": 4, "version": 2}, {"subject_id": 4, "version": 2,
         "subject_code": "SIM-104", "issued_at": LATER}, OfferStatus.PENDING, None),
        # the same subject id: versions order it whatever the codes
        ({"subject_id": 4, "version": 2}, {"subject_id": 4, "version": 1,
         "subject_code": "SIM-104", "issued_at": LATER}, OfferStatus.REJECTED, "older than"),
        # an older server's document (no id) after one with an id: a replay
        ({"subject_id": 4, "version": 1}, {"version": 5, "issued_at": LATER},
         OfferStatus.REJECTED, "without subject_id after one with it"),
        # the first document with an id after an older server's: another subject's rule
        ({"version": 5}, {"subject_id": 4, "version": 1, "issued_at": LATER},
         OfferStatus.PENDING, None),
        ({"version": 5, "issued_at": LATER}, {"subject_id": 4, "version": 9},
         OfferStatus.REJECTED, "not after the held one"),
    ],
    ids=["code-reused", "reused-code-replayed", "renamed", "renamed-older", "legacy-replay",
         "first-with-id", "first-with-id-older"],
)  # fmt: skip
def test_ordering_by_subject_id(
    signing_key: Ed25519PrivateKey,
    tmp_path: Path,
    held: dict[str, object],
    new: dict[str, object],
    status: OfferStatus,
    reason: str | None,
) -> None:
    """Review finding H1: a code renamed and reused by another subject must not make the
    device order two subjects' versions against each other; the subject's id does."""
    applier = _applier(signing_key, simulated(), tmp_path)
    code = {"subject_code": "SIM-004"}
    first = applier.offer(make_document(signing_key, **(code | held)))  # type: ignore[arg-type]
    assert first.status is OfferStatus.PENDING
    applier.apply_if_idle()
    offer = applier.offer(make_document(signing_key, **(code | new)))  # type: ignore[arg-type]
    assert offer.status is status, offer.reason
    if reason is not None:
        assert reason in (offer.reason or "")


@pytest.mark.parametrize("value", [0, -1, True, "4", 1.5])
def test_a_bad_subject_id_is_refused(signing_key: Ed25519PrivateKey, value: object) -> None:
    with pytest.raises(DocumentRejected, match="subject_id must be an integer"):
        verify(
            make_document(signing_key, subject_id=value),  # type: ignore[arg-type]
            public_key=signing_key.public_key(),
            device_serial=SERIAL,
            exo_model="ewalk",
        )
