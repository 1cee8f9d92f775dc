"""An audit export taken while eight writers append to the log (issue 20).

Each export, taken mid-write, must be a prefix of the chain: it starts at 64 zeros, every
line's hash is right, every line links to the one before (the check docs/api.md prints for
auditors, run here as written), and it is the start of the export taken after the writers stop.
"""

from __future__ import annotations

import hashlib
import json
import threading

import pytest

from api.factories import make_token, make_user
from api.helpers import API, Api, bearer
from exotune.server.services import audit

pytestmark = pytest.mark.anyio

WRITERS = 8
ENTRIES = 30  # each, one transaction per entry


def _verify_as_documented(text: str) -> str:
    """docs/api.md's offline check; returns the head hash."""
    hashed = ("at", "actor", "action", "entity_type", "entity_id", "before", "after")
    previous = "0" * 64
    for line in text.splitlines():
        entry = json.loads(line)
        body = json.dumps(
            {k: entry[k] for k in hashed}, sort_keys=True, separators=(",", ":"), ensure_ascii=False
        )
        digest = hashlib.sha256((entry["prev_hash"] + body).encode()).hexdigest()
        assert digest == entry["hash"], entry["id"]
        assert entry["prev_hash"] == previous, f"entry {entry['id']} does not follow the one before"
        previous = entry["hash"]
    return previous


async def test_an_export_during_writes_is_a_verifiable_prefix(api: Api) -> None:
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="admin")))
    errors: list[BaseException] = []
    go = threading.Event()

    def write(k: int) -> None:
        go.wait()
        try:
            for i in range(ENTRIES):
                with api.db() as s:
                    audit.record(
                        s,
                        actor=f"writer-{k}@clinic.example",
                        action="x.race",
                        entity_type="user",
                        entity_id=i,
                        after={"writer": k, "i": i, "note": "=1+1 ✓"},
                    )
        except BaseException as exc:  # noqa: BLE001  (reported by the test, not lost in a thread)
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(k,)) for k in range(WRITERS)]
    for t in threads:
        t.start()
    go.set()
    taken = []
    while any(t.is_alive() for t in threads):
        exported = await api.client.get(f"{API}/audit/export.jsonl", headers=headers)
        assert exported.status_code == 200, exported.text
        taken.append(exported.text)
    for t in threads:
        t.join()
    assert not errors, errors
    final = await api.client.get(f"{API}/audit/export.jsonl", headers=headers)
    assert len(final.text.splitlines()) == WRITERS * ENTRIES
    head = _verify_as_documented(final.text)
    verified = await api.client.get(f"{API}/audit/verify", headers=headers)
    assert verified.json()["head_hash"] == head
    assert taken, "the writers finished before any export was taken"
    for text in taken:
        _verify_as_documented(text)
        assert final.text.startswith(text)
