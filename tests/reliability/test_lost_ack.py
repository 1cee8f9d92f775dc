"""Lost acknowledgements: the server stored a chunk (or a label), its answer never arrived.

A proxy on loopback (``LossyProxy``) sits between the client and a real ``exotune serve``
and swallows the server's answer to every third chunk upload, after the server sent it.
The device's own spool and uploader see a transport error, keep the chunk and send it
again; the server must recognise the re-send (200) and store every chunk exactly once,
with the very samples sent. Labels are made idempotent by ``client_id`` the same way, and
an approval whose answer was lost is approved once (one audit entry, on the device twin):
its re-send is refused with 409. SQLite and PostgreSQL.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
import pytest

from api.helpers import acknowledging
from api.test_live_server import PASSWORD
from api.trialdata import gt_labels, simulated
from exotune.server.settings import Settings

from ._faults_support import (
    API,
    Chunks,
    DeviceUpload,
    LossyProxy,
    assert_stored_once,
    full_run_only_on_postgresql,
    ok,
    record_figures,
    running_clinic,
)
from .conftest import budget

N_CHUNKS = budget(12, 240)
DROP_EVERY = 3  # the answer to every third chunk upload is lost


def every_nth(n: int, method: str, marker: str) -> Callable[[str, str, int], bool]:
    """A drop rule for LossyProxy: the answer to every ``n``-th ``method`` on a ``marker`` path."""
    counter = itertools.count(1)

    def drop(request_method: str, path: str, _n: int) -> bool:
        return request_method == method and marker in path and next(counter) % n == 0

    return drop


def test_lost_acknowledgements_are_resent_and_stored_once(
    settings: Settings, tmp_path: Path
) -> None:
    chunks = Chunks.of(N_CHUNKS)
    labels = gt_labels(simulated())
    full_run_only_on_postgresql(settings)
    backend = settings.effective_database_url.split(":")[0].split("+")[0]
    with running_clinic(settings) as clinic:
        device = clinic.provision("EW-REL-ACK-1", "S-REL-01")
        with LossyProxy(clinic.server.port, every_nth(DROP_EVERY, "PUT", "/chunks/")) as proxy:
            upload = DeviceUpload.open(tmp_path / "spool.sqlite", proxy.url, device)
            try:
                for index in range(N_CHUNKS):
                    assert upload.spool_chunk(chunks, index) == index
                    upload.drain(timeout_s=120)
                stats = upload.uploader.stats
            finally:
                upload.close()
        lost = proxy.dropped
        # Every lost answer was a success the server had committed (201 new, 200 re-send) ...
        assert lost
        assert {d.status for d in lost} <= {200, 201}, lost
        assert len(lost) >= N_CHUNKS // DROP_EVERY
        # ... so each chunk was created once: seen as 201 by the device, or lost with its 201.
        lost_created = sum(d.status == 201 for d in lost)
        assert stats.created + lost_created == N_CHUNKS, (stats, lost)
        assert stats.acknowledged == N_CHUNKS
        assert stats.retries == len(lost)
        assert_stored_once(clinic, device.trial_id, chunks, N_CHUNKS)
        record_figures(
            "lost_ack.chunks",
            backend=backend,
            chunks=N_CHUNKS,
            requests=proxy.forwarded,
            answers_dropped=len(lost),
            resends=stats.retries,
            chunks_stored=N_CHUNKS,
            lost=0,
            duplicated=0,
        )

        # Labels: the observer's client re-sends a label whose answer was lost (same client_id).
        with LossyProxy(clinic.server.port, every_nth(2, "POST", "/labels")) as proxy:
            resends = post_labels(clinic.client(proxy.url), device.trial_id, labels)
        assert len(proxy.dropped) == resends >= len(labels) // 2
        assert {d.status for d in proxy.dropped} <= {200, 201}, proxy.dropped
        with clinic.client() as http:
            stored = ok(http.get(f"{API}/trials/{device.trial_id}/labels"))
        assert sorted(s["client_id"] for s in stored) == sorted(x["client_id"] for x in labels)
        assert sorted(s["pressed_t_s"] for s in stored) == sorted(x["t_s"] for x in labels)
        record_figures(
            "lost_ack.labels",
            backend=backend,
            labels=len(labels),
            requests=proxy.forwarded,
            answers_dropped=len(proxy.dropped),
            labels_stored=len(stored),
            lost=0,
            duplicated=0,
        )

        # An approval whose answer is lost: committed once, a re-send is refused (409).
        with clinic.client() as http:
            body = {"thresholds": {"W-SD": 7.5}}
            proposed = ok(
                http.post(f"{API}/subjects/{device.subject_id}/threshold-sets", json=body)
            )
        approval = {"password": PASSWORD, "meaning": "approved for use"} | acknowledging(proposed)
        url = f"{API}/threshold-sets/{proposed['id']}/approve"
        with (
            LossyProxy(clinic.server.port, every_nth(1, "POST", "/approve")) as proxy,
            clinic.client(proxy.url) as http,
        ):
            with pytest.raises(httpx.TransportError):
                http.post(url, json=approval, headers={"If-Match": "1"})
        assert [d.status for d in proxy.dropped] == [200]
        with clinic.client() as http:
            again = http.post(url, json=approval, headers={"If-Match": "1"})
            assert again.status_code == 409, again.text
            entries = ok(
                http.get(
                    f"{API}/audit",
                    params={"action": "threshold_set.approved", "entity_id": str(proposed["id"])},
                )
            )
            desired = ok(http.get(f"{API}/device/state", headers=device.auth))["desired"]
        assert len(entries) == 1, entries
        assert desired["threshold_set"]["threshold_set_id"] == proposed["id"]
        clinic.verify_audit()


def post_labels(http: httpx.Client, trial_id: int, labels: list[dict[str, Any]]) -> int:
    """POST each label until acknowledged, re-sending after a transport error; the re-sends."""
    resends = 0
    with http:
        for label in labels:
            for _attempt in range(5):  # a re-send carries the same client_id
                try:
                    response = http.post(f"{API}/trials/{trial_id}/labels", json=label)
                except httpx.TransportError:
                    resends += 1
                    continue
                ok(response)
                break
            else:
                raise AssertionError(f"label {label['client_id']} never acknowledged")
    return resends
