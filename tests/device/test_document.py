"""What a device accepts (docs/device-channel.md §1): every check refuses with its reason."""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from exotune.core.types import DetectorConfig, ThresholdSet, Transition
from exotune.device import document
from exotune.device.applier import OfferStatus, ThresholdApplier
from exotune.device.state import StateDir

from .helpers import SERIAL, make_document


def _verify(doc: Any, key: Ed25519PrivateKey, **kw: str) -> document.Accepted:
    return document.verify(
        doc,
        public_key=key.public_key(),
        device_serial=kw.get("serial", SERIAL),
        exo_model=kw.get("exo", "ewalk"),
    )


def test_sign_verify_round_trip(signing_key: Ed25519PrivateKey) -> None:
    thresholds = ThresholdSet.default("ewalk").with_values({Transition.W_SD: 7.5})
    doc = make_document(signing_key, thresholds=thresholds, version=3)
    accepted = _verify(doc, signing_key)
    assert accepted.version == 3
    assert accepted.thresholds == thresholds
    assert accepted.hash == document.document_hash(doc)
    assert doc["key_id"] == document.key_id(signing_key.public_key())
    # deterministic: the same document signs to the same bytes
    assert make_document(signing_key, thresholds=thresholds, version=3) == doc


def _tampered(doc: dict[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(doc)
    out["thresholds"]["W-SD"] = 1.0
    return out


def _missing(doc: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in doc.items() if k != "approved_by"}


@pytest.mark.parametrize(
    ("make", "kw", "reason"),
    [
        (_tampered, {}, "the signature does not verify"),
        (lambda d: d, {"serial": "EW-OTHER"}, "is for device 'EW-TEST-1', not 'EW-OTHER'"),
        (lambda d: d, {"exo": "autonomyo"}, "is for a 'ewalk' exoskeleton, not 'autonomyo'"),
        (_missing, {}, "lacks ['approved_by']"),
        (lambda d: d | {"format": "other/1"}, {}, "unknown document format"),
        (lambda d: d | {"signature": "not base64!"}, {}, "the signature does not verify"),
        (lambda d: [d], {}, "is not a JSON object"),
    ],
    ids=["tampered", "wrong-serial", "wrong-exo", "missing-field", "format", "garbage-sig", "list"],
)
def test_refused_with_a_reason(
    signing_key: Ed25519PrivateKey, make: Any, kw: dict[str, str], reason: str
) -> None:
    doc = make(make_document(signing_key))
    with pytest.raises(document.DocumentRejected) as caught:
        _verify(doc, signing_key, **kw)
    assert reason in str(caught.value)


def test_out_of_omega_is_refused_even_when_signed(signing_key: Ed25519PrivateKey) -> None:
    # The server never signs such a set, but a device must not trust that.
    bad = ThresholdSet.default("ewalk").with_values({Transition.W_SA: 80.0})
    with pytest.raises(document.DocumentRejected, match=r"W-SA = 80.0 is outside \[30, 65\]"):
        _verify(make_document(signing_key, thresholds=bad), signing_key)


def test_a_detector_setting_outside_its_envelope_is_refused_even_when_signed(
    signing_key: Ed25519PrivateKey,
) -> None:
    detector = DetectorConfig().to_dict() | {"icf2_max_mhf_age_s": 15.0}
    doc = make_document(signing_key, detector=detector)
    with pytest.raises(document.DocumentRejected, match=r"icf2_max_mhf_age_s must lie in"):
        _verify(doc, signing_key)


def _without_the_mhf_age_bound() -> dict[str, Any]:
    """Detector settings as documents signed before ``icf2_max_mhf_age_s`` existed carry them."""
    detector = DetectorConfig().to_dict()
    del detector["icf2_max_mhf_age_s"]
    return detector


def test_a_document_signed_before_the_mhf_age_bound_applies_with_the_default(
    signing_key: Ed25519PrivateKey, tmp_path: Path
) -> None:
    old = make_document(signing_key, version=1, detector=_without_the_mhf_age_bound())
    assert _verify(old, signing_key).thresholds.detector.icf2_max_mhf_age_s == 1.0
    state = StateDir(tmp_path / "state")
    applier = _applier(signing_key, state)
    assert applier.offer(old).status is OfferStatus.PENDING
    assert applier.apply_if_idle() is not None
    # Kept as last-known-good, it still loads after a restart of the new client.
    loaded = state.load_lkg(
        public_key=signing_key.public_key(), device_serial=SERIAL, exo_model="ewalk"
    )
    assert loaded.accepted is not None
    assert loaded.accepted.thresholds.detector == DetectorConfig()
    # An upgraded server re-issues the same version with the setting written out: the same
    # thresholds, so not "a changed set needs a new version".
    reissued = make_document(signing_key, version=1, issued_at="2026-12-15T08:00:00Z")
    assert reissued["detector"]["icf2_max_mhf_age_s"] == 1.0
    assert applier.offer(reissued).status is OfferStatus.PENDING


def test_wrong_key_is_refused(signing_key: Ed25519PrivateKey) -> None:
    doc = make_document(signing_key)
    other = Ed25519PrivateKey.generate()
    with pytest.raises(document.DocumentRejected, match="not with this device's pinned"):
        _verify(doc, other)
    # the attacker's key_id with the attacker's signature still fails the pinned key
    forged = make_document(other)
    with pytest.raises(document.DocumentRejected, match="pinned server key"):
        _verify(forged, signing_key)


def _applier(key: Ed25519PrivateKey, state: StateDir) -> ThresholdApplier:
    return ThresholdApplier(
        device_serial=SERIAL,
        exo_model="ewalk",
        public_key=key.public_key(),
        sample_rate_hz=100.0,
        grf_reference=700.0,
        save_lkg=state.save_lkg,
    )


@pytest.mark.parametrize(
    "bad",
    ["tampered", "serial", "exo", "omega", "key", "missing", "older"],
)
def test_applier_rejects_and_keeps_last_known_good(
    signing_key: Ed25519PrivateKey, tmp_path: Path, bad: str
) -> None:
    state = StateDir(tmp_path / "state")
    applier = _applier(signing_key, state)
    good = make_document(signing_key, version=4)
    assert applier.offer(good).status is OfferStatus.PENDING
    assert applier.apply_if_idle() is not None  # no samples yet: applied at once
    stored = state.lkg_path.read_bytes()

    thresholds = ThresholdSet.default("ewalk").with_values({Transition.W_SD: 6.0})
    candidates = {
        "tampered": _tampered(make_document(signing_key, version=5)),
        "serial": make_document(signing_key, version=5, serial="EW-OTHER"),
        "exo": make_document(signing_key, version=5, exo_model="autonomyo"),
        "omega": make_document(
            signing_key, version=5, thresholds=thresholds.with_values({Transition.SD_W: 30.0})
        ),
        "key": make_document(Ed25519PrivateKey.generate(), version=5),
        "missing": _missing(make_document(signing_key, version=5)),
        "older": make_document(signing_key, version=3, thresholds=thresholds),
    }
    offer = applier.offer(candidates[bad])
    assert offer.status is OfferStatus.REJECTED
    assert offer.reason
    assert applier.last_rejection is not None
    assert applier.last_rejection.reason == offer.reason
    if bad == "older":
        assert offer.reason == "version 3 is older than version 4 already held: a replay"
        assert offer.version == 3
    assert applier.applied is not None
    assert applier.applied.version == 4
    assert applier.pending is None
    assert state.lkg_path.read_bytes() == stored  # last-known-good untouched
    assert applier.thresholds.values == ThresholdSet.default("ewalk").values


def test_equal_version_and_hash_is_a_noop(signing_key: Ed25519PrivateKey, tmp_path: Path) -> None:
    applier = _applier(signing_key, StateDir(tmp_path))
    doc = make_document(signing_key, version=2)
    assert applier.offer(doc).status is OfferStatus.PENDING
    assert applier.offer(doc).status is OfferStatus.NOOP
    applier.apply_if_idle()
    assert applier.offer(copy.deepcopy(doc)).status is OfferStatus.NOOP
    assert len(applier.history) == 1


def test_a_version_0_document_must_hold_the_defaults(signing_key: Ed25519PrivateKey) -> None:
    """Version 0 is the exoskeleton's Table I defaults for a subject with nothing approved."""
    defaults = make_document(signing_key, version=0, threshold_set_id=None, approved_by=None)
    accepted = _verify(defaults, signing_key)
    assert (accepted.version, accepted.thresholds) == (0, ThresholdSet.default("ewalk"))
    tuned = ThresholdSet.default("ewalk").with_values({Transition.W_S: 21.0})
    forged = make_document(signing_key, thresholds=tuned, version=0, threshold_set_id=None)
    with pytest.raises(document.DocumentRejected, match="must hold the ewalk Table I defaults"):
        _verify(forged, signing_key)
    named = make_document(signing_key, version=0, threshold_set_id=7)
    with pytest.raises(document.DocumentRejected, match="names no threshold set"):
        _verify(named, signing_key)
    other_model = make_document(
        signing_key, version=0, threshold_set_id=None, exo_model="autonomyo"
    )
    with pytest.raises(document.DocumentRejected, match="autonomyo"):
        _verify(other_model, signing_key)
    with pytest.raises(document.DocumentRejected, match="integer ≥ 0"):
        _verify(make_document(signing_key, version=-1), signing_key)
