"""Domain types: Table I defaults, Ω validation, JSON round trip."""

from __future__ import annotations

import json
from dataclasses import fields

import pytest
from hypothesis import given
from hypothesis import strategies as st

from exotune.core.types import (
    ENVELOPE,
    EXO_MODELS,
    ICF,
    ICF_OF,
    SEARCH_SPACE,
    DetectorConfig,
    Mode,
    Pair,
    ThresholdOutOfBoundsError,
    ThresholdSet,
    Transition,
)


def test_table_i_defaults() -> None:
    ewalk = ThresholdSet.default("ewalk")
    auto = ThresholdSet.default("autonomyo")
    assert ewalk.as_dict() == {
        Transition.W_S: 23.32,
        Transition.S_W: -4.32,
        Transition.W_SA: 50.52,
        Transition.SA_W: 51.21,
        Transition.W_SD: 10.37,
        Transition.SD_W: 9.62,
    }
    assert auto[Transition.W_SD] == 13.37
    assert ewalk.thr_band_deg == (62.0, 75.0)
    assert auto.thr_band_deg == (55.0, 70.0)
    ewalk.validate()
    auto.validate()


def test_transition_structure() -> None:
    assert Transition.W_SA.source is Mode.WALK
    assert Transition.SA_W.target is Mode.WALK
    assert [t.lower_bounded for t in Transition] == [True, False, True, False, True, False]
    assert Transition.between(Mode.SIT, Mode.STAIR_ASCENT) is None
    assert Pair.parse("W-SD/SD-W") is Pair.STAIR_DESCENT
    assert Pair.parse("sd") is Pair.STAIR_DESCENT
    assert Pair.parse("SA-W") is Pair.STAIR_ASCENT
    assert ICF_OF[Transition.W_S] is ICF.THR_VELOCITY
    with pytest.raises(ValueError, match="unknown transition pair"):
        Pair.parse("W-X")


def test_out_of_omega_is_refused_with_a_message() -> None:
    bad = ThresholdSet.default("ewalk").with_values(
        {Transition.W_SD: 30.0, Transition.S_W: float("nan")}
    )
    with pytest.raises(ThresholdOutOfBoundsError) as err:
        bad.validate()
    assert "W-SD = 30.0 is outside [0, 25]" in str(err.value)
    assert "S-W" in str(err.value)


@given(
    st.tuples(
        *[
            st.floats(min_value=SEARCH_SPACE[t.pair][0], max_value=SEARCH_SPACE[t.pair][1])
            for t in Transition
        ]
    ),
    st.sampled_from(["ewalk", "autonomyo"]),
    st.floats(min_value=2.0, max_value=50.0),  # the envelope of velocity_cutoff_hz
)
def test_json_round_trip(values: tuple[float, ...], exo: str, cutoff: float) -> None:
    ts = ThresholdSet.default(exo).with_values(dict(zip(Transition, values, strict=True)))
    ts = ThresholdSet(
        ts.exo_model, ts.values, ts.thr_band_deg, DetectorConfig(velocity_cutoff_hz=cutoff)
    )
    back = ThresholdSet.from_json(ts.to_json())
    assert back == ts
    assert back.validate() is back


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ("{", "not valid JSON"),
        ("[]", "JSON object"),
        ('{"thresholds": {}}', "lacks 'exo_model'"),
        ('{"exo_model": "ewalk", "thresholds": {"W-S": 1}}', "missing"),
        (
            '{"exo_model": "ewalk", "thresholds": {"W-S": "x", "S-W": 0, "W-SA": 50,'
            ' "SA-W": 50, "W-SD": 10, "SD-W": 9}}',
            "must be a number",
        ),
        (
            '{"exo_model": "other", "thresholds": {"W-S": 1, "S-W": 0, "W-SA": 50,'
            ' "SA-W": 50, "W-SD": 10, "SD-W": 9}}',
            "thr_band_deg",
        ),
    ],
)
def test_bad_threshold_documents(doc: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ThresholdSet.from_json(doc)


def test_unknown_detector_setting_is_refused() -> None:
    doc = json.loads(ThresholdSet.default("ewalk").to_json())
    doc["detector"]["bogus"] = 1
    with pytest.raises(ValueError, match="bogus"):
        ThresholdSet.from_dict(doc)


def test_detector_config_checks_hysteresis_order() -> None:
    with pytest.raises(ValueError, match="hs_release_fraction"):
        DetectorConfig(hs_threshold_fraction=0.1, hs_release_fraction=0.2)


@pytest.mark.parametrize(
    ("detector", "message"),
    [
        ({"grf_reference": 0}, "grf_reference must be positive"),
        ({"grf_reference": -5.0}, "grf_reference must be positive"),
        ({"hs_reference_percentile": 150}, "hs_reference_percentile"),
        ({"thr_hysteresis_deg": -1}, "thr_hysteresis_deg must not be negative"),
        ({"velocity_cutoff_hz": "x"}, "must be a number"),
        ({"mhf_min_angle_deg": None}, "must be a number"),
        ({"hs_refractory_s": "0.3"}, "must be a number"),
        ({"mhf_requires_swing": 1}, "true or false"),
        ({"velocity_cutoff_hz": float("nan")}, "finite"),
        ({"icf2_max_mhf_age_s": 0.3}, r"icf2_max_mhf_age_s must lie in \[0.5, 2\] s"),
        ({"icf2_max_mhf_age_s": 15.0}, r"icf2_max_mhf_age_s must lie in \[0.5, 2\] s"),
        ({"icf2_max_mhf_age_s": None}, "must be a number"),
    ],
)
def test_bad_detector_settings_are_refused(detector: dict[str, object], message: str) -> None:
    doc = ThresholdSet.default("ewalk").to_dict()
    doc["detector"] = detector
    with pytest.raises(ValueError, match=message):
        ThresholdSet.from_dict(doc)


@pytest.mark.parametrize("band", [5, [None, 1], ["a", "b"], [1, 2, 3], [True, 70]])
def test_bad_thr_band_is_refused(band: object) -> None:
    doc = ThresholdSet.default("ewalk").to_dict()
    doc["thr_band_deg"] = band
    with pytest.raises(ValueError, match="thr_band_deg"):
        ThresholdSet.from_dict(doc)


def test_a_document_from_before_the_mhf_age_bound_loads_with_the_default() -> None:
    doc = ThresholdSet.default("ewalk").to_dict()
    assert doc["detector"]["icf2_max_mhf_age_s"] == 1.0
    del doc["detector"]["icf2_max_mhf_age_s"]
    loaded = ThresholdSet.from_dict(doc)
    assert loaded.detector.icf2_max_mhf_age_s == 1.0
    assert loaded == ThresholdSet.default("ewalk")
    doc["detector"]["icf2_max_mhf_age_s"] = 1.5
    assert ThresholdSet.from_json(json.dumps(doc)).detector.icf2_max_mhf_age_s == 1.5


def test_detector_must_be_an_object() -> None:
    doc = ThresholdSet.default("ewalk").to_dict()
    doc["detector"] = 5
    with pytest.raises(ValueError, match="'detector' must be an object"):
        ThresholdSet.from_dict(doc)


# --- the safe envelope (ARCHITECTURE 2.10) ------------------------------------------------


def test_every_numeric_detector_setting_has_a_documented_bound() -> None:
    numeric = {f.name for f in fields(DetectorConfig) if f.name != "mhf_requires_swing"}
    bounded = {name for name in ENVELOPE if not name.startswith("thr_band_")}
    assert numeric == bounded  # a new setting cannot reach a device unbounded
    for bound in ENVELOPE.values():
        assert bound.low < bound.high
        assert len(bound.reason) > 20  # the physiological or engineering reason, in words
    default = DetectorConfig()
    for name in bounded:
        value = getattr(default, name)
        assert value is None or ENVELOPE[name].low <= value <= ENVELOPE[name].high, name
    for exo in EXO_MODELS:
        assert ThresholdSet.default(exo).envelope_problems() == []


@pytest.mark.parametrize(
    ("band", "detector", "needle"),
    [
        ((-1e300, 1e300), {}, "thr_band_low_deg"),
        ((62.0, 62.5), {}, "thr_band_width_deg"),
        ((10.0, 20.0), {}, "thr_band_low_deg"),
        ((62.0, 75.0), {"mhf_refractory_s": 1e300}, "mhf_refractory_s"),
        ((62.0, 75.0), {"hs_refractory_s": 5.0}, "hs_refractory_s"),
        ((62.0, 75.0), {"thr_hysteresis_deg": 1e308}, "thr_hysteresis_deg"),
        ((62.0, 75.0), {"grf_reference": 1e-300}, "grf_reference"),
        ((62.0, 75.0), {"velocity_cutoff_hz": 1e6}, "velocity_cutoff_hz"),
        ((62.0, 75.0), {"mhf_arm_velocity_deg_s": 1e9}, "mhf_arm_velocity_deg_s"),
    ],
)
def test_a_set_outside_the_envelope_is_refused_in_words(
    band: tuple[float, float], detector: dict[str, float], needle: str
) -> None:
    # The values an attack got signed and applied (issue 17): each is named, with its reason.
    ts = ThresholdSet(
        "ewalk", ThresholdSet.default("ewalk").values, band, DetectorConfig(**detector)
    )
    problems = ts.envelope_problems()
    assert [p for p in problems if p.startswith(needle)], problems
    assert all("safe envelope" in p for p in problems)
    with pytest.raises(ThresholdOutOfBoundsError, match=needle):
        ts.validate()
    with pytest.raises(ThresholdOutOfBoundsError, match=needle):
        ThresholdSet.from_dict(ts.to_dict()).validate()
