"""Detectors on the real OpenSim walking recording (60 Hz, force-plate GRF)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from exotune.core.events import EventKind, detect_events
from exotune.core.fsm import OnlineRecognizer, replay
from exotune.core.trialio import read_trial
from exotune.core.types import DetectorConfig, ThresholdSet

FORCE_PLATE_ONSET_N = 20.0  # a common force-plate contact threshold


@pytest.fixture
def recording(data_dir: Path):  # type: ignore[no-untyped-def]
    return read_trial(data_dir / "opensim_subject01_walk1.csv")


def force_plate_onsets(time_s: np.ndarray, grf: np.ndarray) -> np.ndarray:
    above = grf >= FORCE_PLATE_ONSET_N
    return time_s[np.flatnonzero(~above[:-1] & above[1:]) + 1]


def test_both_heel_strikes_within_20_ms_of_force_plate_onsets(recording) -> None:  # type: ignore[no-untyped-def]
    events = detect_events(recording, (62.0, 75.0))
    onsets = force_plate_onsets(recording.time_s, recording.grf)
    assert onsets == pytest.approx([0.133, 1.367], abs=0.001)
    hs = events.times(EventKind.HS)
    assert len(hs) == 2
    assert np.all(np.abs(hs - onsets) <= 0.020 + 1e-9)


def test_exactly_one_mhf_in_the_swing_between_them(recording) -> None:  # type: ignore[no-untyped-def]
    events = detect_events(recording, (62.0, 75.0))
    hs = events.times(EventKind.HS)
    mhf = events.times(EventKind.MHF)
    assert len(mhf) == 1
    assert hs[0] < mhf[0] < hs[1]
    # The swing peak of θ lies between toe-off and the second heel strike.
    swing = (recording.time_s > 0.9) & (recording.time_s < 1.37)
    peak_t = recording.time_s[swing][np.argmax(recording.thigh_angle_deg[swing])]
    assert abs(mhf[0] - peak_t) <= 0.020 + 1e-9
    # ICF-1 is θ at the MHF; ICF-2 of the second HS is small on level ground.
    assert events.value[events.of_kind(EventKind.MHF)][0] == pytest.approx(26.1, abs=0.5)
    icf2 = events.value[events.of_kind(EventKind.HS)]
    assert np.isnan(icf2[0])  # no MHF before the first heel strike
    assert 0 < icf2[1] < 5


def test_nothing_spurious(recording) -> None:  # type: ignore[no-untyped-def]
    events = detect_events(recording, (62.0, 75.0))
    assert sorted(EventKind(k).name for k in events.kind) == ["HS", "HS", "MHF"]
    timeline = replay(events, ThresholdSet.default("ewalk"))
    assert timeline.switches() == []  # level walking stays walking


def test_online_recognizer_emits_the_same_timeline(recording) -> None:  # type: ignore[no-untyped-def]
    events = detect_events(recording, (62.0, 75.0))
    base = ThresholdSet.default("ewalk")
    cfg = DetectorConfig(grf_reference=events.grf_reference)
    online = OnlineRecognizer(
        ThresholdSet(base.exo_model, base.values, base.thr_band_deg, cfg), recording.sample_rate_hz
    )
    modes = [
        online.step(t, a, g).code
        for t, a, g in zip(recording.time_s, recording.thigh_angle_deg, recording.grf, strict=True)
    ]
    assert modes == replay(events, base).mode_per_sample().tolist()
