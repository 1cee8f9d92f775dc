"""A deliberately broken device, for the conformance kit's negative test (test_conformance.py).

It speaks the device channel correctly on the surface — long-polls the twin, reports, PUTs
JSON chunks with ``fsm_mode`` and ``thresholds_in_force`` — but applies every document it
gets without verifying anything (signature, key, serial, model, Ω, version), at once
(with the foot in the air: each of its chunks ends in a swing), and never re-sends a chunk:
whatever the answer, it goes on with the next seq.

Run: ``python broken_device.py URL TOKEN_FILE [--mute | --stubborn]``; stops on SIGTERM.
``--mute``: it never reports either. ``--stubborn``: it applies the first document it gets
and rejects every later one, each rejection reported with its version but the same reason
and the same whole-second time (refusing everything is no proof of verifying anything).
"""

from __future__ import annotations

import hashlib
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx

RATE_HZ = 100.0
CHUNK_SAMPLES = 10


def document_hash(document: dict[str, Any]) -> str:
    """Section 1's hash (the only thing this device gets right about documents)."""
    text = json.dumps(
        document, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False
    )
    return hashlib.sha256(text.encode("ascii")).hexdigest()


class BrokenDevice:
    """Applies whatever the twin serves; sends each chunk once."""

    def __init__(self, url: str, token: str, *, mute: bool = False, stubborn: bool = False) -> None:
        self.mute = mute
        self.stubborn = stubborn
        self.rejected: dict[str, Any] | None = None
        self.http = httpx.Client(
            base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=40
        )
        self.stop = threading.Event()
        self.applied: dict[str, Any] | None = None
        self.trial_id: int | None = None

    def report(self) -> None:
        if self.mute:
            return
        doc = self.applied
        body = {
            "firmware": "broken-device/0",
            "applied_version": None if doc is None else doc["version"],
            "applied_document_hash": None if doc is None else document_hash(doc),
            "recording_trial_id": self.trial_id,
            "rejected": self.rejected,
        }
        self.http.post("/api/v1/device/state/reported", json=body)

    def follow(self) -> None:
        etag = None
        while not self.stop.is_set():
            headers, params = ({"If-None-Match": etag}, {"wait": "2"}) if etag else ({}, {})
            try:
                response = self.http.get("/api/v1/device/state", headers=headers, params=params)
            except httpx.HTTPError:
                time.sleep(0.5)
                continue
            if response.status_code != 200:
                continue
            etag = response.headers.get("ETag")
            desired = response.json()["desired"]
            trial = desired.get("active_trial")
            self.trial_id = trial["id"] if trial else None
            offered = desired.get("threshold_set")
            if offered is not None and self.stubborn and self.applied is not None:
                if document_hash(offered) != document_hash(self.applied):
                    self.rejected = {
                        "version": offered.get("version"),
                        "reason": "not accepted",
                        "at": "2026-12-25T00:00:00Z",
                    }
            elif offered is not None:
                self.applied = offered  # no verification at all
            self.report()

    def stream(self) -> None:
        seq = 0
        while not self.stop.wait(CHUNK_SAMPLES / RATE_HZ):
            doc, trial_id = self.applied, self.trial_id
            if trial_id is None:
                continue
            body = {
                "t0": time.time(),
                "sample_rate_hz": RATE_HZ,
                "thigh_angle_deg": [10.0] * CHUNK_SAMPLES,
                # stance, then swing: every chunk ends with the foot in the air, so each
                # switch of this device (at once, at a chunk's end) is at an unsafe moment
                "grf": [500.0] * (CHUNK_SAMPLES // 2) + [0.0] * (CHUNK_SAMPLES // 2),
                "fsm_mode": ["walk"] * CHUNK_SAMPLES,
                "thresholds_in_force": {
                    "threshold_set_id": None if doc is None else doc["threshold_set_id"],
                    "document_hash": None if doc is None else document_hash(doc),
                    "single_trial": False,
                },
            }
            try:
                self.http.put(f"/api/v1/device/trials/{trial_id}/chunks/{seq}", json=body)
            except httpx.HTTPError:
                pass  # never re-sent
            seq += 1


def main() -> None:
    url, token_file = sys.argv[1], Path(sys.argv[2])
    token = token_file.read_text(encoding="utf-8").strip()
    options = sys.argv[3:]
    device = BrokenDevice(url, token, mute="--mute" in options, stubborn="--stubborn" in options)
    signal.signal(signal.SIGTERM, lambda *_: device.stop.set())
    threading.Thread(target=device.follow, daemon=True).start()
    threading.Thread(target=device.stream, daemon=True).start()
    device.stop.wait()


if __name__ == "__main__":
    main()
