"""The state directory: atomic last-known-good, re-verified on load; refused files kept aside."""

from __future__ import annotations

import base64
import json
from collections.abc import Callable
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from exotune.core.types import ThresholdSet, Transition
from exotune.device import document
from exotune.device.client import DeviceClient, DeviceConfig
from exotune.device.state import (
    LoadedLkg,
    StateDir,
    load_public_key,
    public_key_pem,
    write_atomically,
)

from .helpers import SERIAL, make_document


def _load(state: StateDir, key: Ed25519PrivateKey) -> LoadedLkg:
    return state.load_lkg(public_key=key.public_key(), device_serial=SERIAL, exo_model="ewalk")


def test_written_atomically_and_verified_again_on_load(
    signing_key: Ed25519PrivateKey, tmp_path: Path
) -> None:
    state = StateDir(tmp_path / "state")
    thresholds = ThresholdSet.default("ewalk").with_values({Transition.W_SA: 45.0})
    doc = make_document(signing_key, thresholds=thresholds, version=7)
    state.save_lkg(doc)
    assert sorted(p.name for p in state.path.iterdir()) == ["last-known-good.json"]  # no temp
    assert state.lkg_path.stat().st_mode & 0o777 == 0o600
    assert json.loads(state.lkg_path.read_text()) == doc  # exactly as signed
    loaded = _load(state, signing_key)
    assert loaded.accepted is not None
    assert loaded.problem is None
    assert loaded.accepted.thresholds == thresholds
    assert loaded.accepted.hash == document.document_hash(doc)


def test_replacing_keeps_one_whole_file(tmp_path: Path) -> None:
    path = tmp_path / "f.json"
    write_atomically(path, b"old")
    write_atomically(path, b"new content")
    assert path.read_bytes() == b"new content"
    assert [p.name for p in tmp_path.iterdir()] == ["f.json"]


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _tamper(path: Path) -> None:
    doc = json.loads(path.read_text())
    doc["thresholds"]["W-SD"] = 2.0  # a plausible, in-bounds edit
    path.write_text(json.dumps(doc))


@pytest.mark.parametrize(
    ("spoil", "reason"),
    [
        (_truncate, "it is not valid JSON"),
        (_tamper, "the signature does not verify"),
    ],
    ids=["truncated", "tampered"],
)
def test_a_spoiled_file_is_refused_kept_aside_and_the_defaults_run(
    signing_key: Ed25519PrivateKey, tmp_path: Path, spoil: Callable[[Path], None], reason: str
) -> None:
    state = StateDir(tmp_path / "state")
    thresholds = ThresholdSet.default("ewalk").with_values({Transition.W_SD: 5.5})
    state.save_lkg(make_document(signing_key, thresholds=thresholds, version=2))
    spoil(state.lkg_path)
    spoiled = state.lkg_path.read_bytes()
    state.pin_key(signing_key.public_key())

    client = DeviceClient(
        DeviceConfig(
            server_url="http://127.0.0.1:9",  # never contacted: the client is not started
            token="t",
            serial=SERIAL,
            exo_model="ewalk",
            state_dir=state.path,
        ),
        sample_rate_hz=100.0,
        grf_reference=700.0,
    )
    try:
        assert client.applier.applied is None
        assert client.applier.thresholds.values == ThresholdSet.default("ewalk").values
        rejection = client.applier.last_rejection
        assert rejection is not None
        assert reason in rejection.reason
        assert "last-known-good" in rejection.reason
        body = client.report_body()
        assert body["applied_version"] is None
        assert reason in body["rejected"]["reason"]
        assert body["dead_letter_chunks"] == 0
    finally:
        client.spool.close()
    assert not state.lkg_path.exists()
    kept = list(state.path.glob("last-known-good.rejected-*.json"))
    assert len(kept) == 1
    assert kept[0].read_bytes() == spoiled


def test_a_document_for_another_device_is_refused_on_load(
    signing_key: Ed25519PrivateKey, tmp_path: Path
) -> None:
    state = StateDir(tmp_path)
    state.save_lkg(make_document(signing_key, serial="EW-ELSEWHERE"))
    loaded = _load(state, signing_key)
    assert loaded.accepted is None
    assert loaded.problem is not None
    assert "not 'EW-TEST-1'" in loaded.problem
    assert loaded.quarantined_to is not None
    assert loaded.quarantined_to.exists()


def test_the_pinned_key_round_trips_and_refuses_garbage(
    signing_key: Ed25519PrivateKey, tmp_path: Path
) -> None:
    state = StateDir(tmp_path)
    assert state.pinned_key() is None
    state.pin_key(signing_key.public_key())
    pinned = state.pinned_key()
    assert pinned is not None
    assert document.key_id(pinned) == document.key_id(signing_key.public_key())
    raw = document.raw_public_key(signing_key.public_key())
    assert document.key_id(load_public_key(base64.b64encode(raw))) == document.key_id(pinned)
    assert load_public_key(public_key_pem(pinned)) is not None
    state.key_path.write_text("-----BEGIN PUBLIC KEY-----\nnope\n-----END PUBLIC KEY-----\n")
    with pytest.raises(ValueError, match="server-key.pem"):
        state.pinned_key()
