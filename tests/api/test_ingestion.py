"""Chunk ingestion: 201 new, 200 identical re-send, 409 conflicts, 422 bad payloads, gaps."""

from __future__ import annotations

import asyncio
from datetime import datetime
from typing import Any

import pytest

from exotune.server.db.models import DeviceRow, SampleChunkRow

from .factories import (
    count_rows,
    make_device,
    make_recording_trial,
    make_token,
    make_user,
)
from .helpers import API, Api, bearer
from .trialdata import binary_chunk

pytestmark = pytest.mark.anyio

BINARY = {"Content-Type": "application/octet-stream"}
JSON = {"Content-Type": "application/json"}


def chunk(n: int = 5, *, t0: float = 0.0, angle: float = 10.0, **extra: Any) -> dict[str, Any]:
    """A small valid JSON chunk."""
    return {
        "t0": t0,
        "sample_rate_hz": 100.0,
        "thigh_angle_deg": [angle + i for i in range(n)],
        "grf": [1.0] * n,
    } | extra


async def _recording(api: Api) -> tuple[int, dict[str, str], dict[str, str], dict[str, str]]:
    """A recording trial, its device's headers, another device's and an observer's."""
    with api.db() as s:
        device, token = make_device(s)
        _other, other_token = make_device(s)
        user = make_user(s, role="observer")
        trial = make_recording_trial(s, device=device, user=user)
        return trial.id, bearer(token), bearer(other_token), bearer(make_token(s, user))


async def test_resend_conflict_out_of_order_and_gaps(api: Api) -> None:
    trial_id, device, other, observer = await _recording(api)
    url = f"{API}/device/trials/{trial_id}/chunks"
    first = await api.client.put(f"{url}/0", json=chunk(), headers=device)
    assert first.status_code == 201, first.text
    again = await api.client.put(f"{url}/0", json=chunk(), headers=device)
    assert again.status_code == 200
    assert again.json() == first.json()
    # The same float32 values as a binary body are the same chunk.
    same = binary_chunk(0.0, 100.0, [10.0 + i for i in range(5)], [1.0] * 5)
    assert (
        await api.client.put(f"{url}/0", content=same, headers=device | BINARY)
    ).status_code == 200
    changed = await api.client.put(f"{url}/0", json=chunk(angle=11.0), headers=device)
    assert changed.status_code == 409
    assert "different samples" in changed.json()["detail"]

    for seq in (5, 2, 3):
        response = await api.client.put(f"{url}/{seq}", json=chunk(t0=seq * 0.05), headers=device)
        assert response.status_code == 201, response.text
    meta = (await api.client.get(f"{API}/trials/{trial_id}", headers=observer)).json()
    assert meta["missing_seqs"] == [1, 4]
    assert meta["received_seqs"] == [
        {"first": 0, "last": 0},
        {"first": 2, "last": 3},
        {"first": 5, "last": 5},
    ]
    assert meta["sample_count"] == 20
    gaps = await api.client.get(f"{API}/trials/{trial_id}/evaluation", headers=observer)
    assert gaps.status_code == 409
    assert "missing chunks 1, 4" in gaps.json()["detail"]

    assert (await api.client.put(f"{url}/9", json=chunk(), headers=other)).status_code == 403
    assert (await api.client.put(f"{url}/9", json=chunk(), headers=observer)).status_code == 401
    missing = await api.client.put(
        f"{API}/device/trials/99999/chunks/0", json=chunk(), headers=device
    )
    assert missing.status_code == 404

    with api.db() as s:
        seen = s.query(DeviceRow.last_seen_at).filter(DeviceRow.last_seen_at.is_not(None)).all()
    assert len(seen) == 1
    assert isinstance(seen[0][0], datetime)

    stop = await api.client.post(f"{API}/trials/{trial_id}/stop", headers=observer)
    assert stop.status_code == 200
    late = await api.client.put(f"{url}/6", json=chunk(), headers=device)
    assert late.status_code == 409
    assert "stopped" in late.json()["detail"]
    resent = await api.client.put(f"{url}/5", json=chunk(t0=0.25), headers=device)
    assert resent.status_code == 200  # an unacknowledged chunk can still be confirmed


async def test_concurrent_uploads_are_each_decided_once(api: Api) -> None:
    """Uploads in flight together (with SQLite: written by one group commit) each get theirs."""
    trial_id, device, _other, observer = await _recording(api)
    url = f"{API}/device/trials/{trial_id}/chunks"
    assert (await api.client.put(f"{url}/0", json=chunk(), headers=device)).status_code == 201
    uploads = [(seq, chunk(t0=seq * 0.05)) for seq in range(1, 9)]
    uploads += [(9, chunk(angle=20.0)), (9, chunk(angle=20.0)), (9, chunk(angle=21.0))]
    uploads += [(10, chunk() | {"sample_rate_hz": 200.0})]
    responses = await asyncio.gather(
        *(api.client.put(f"{url}/{seq}", json=body, headers=device) for seq, body in uploads)
    )
    assert [r.status_code for r in responses[:8]] == [201] * 8
    assert responses[-1].status_code == 422  # the others' batch is not spoiled by it
    contenders = responses[8:11]
    (winner,) = [r for r in contenders if r.status_code == 201]
    for response in contenders:
        if response is not winner:
            same = response.request.content == winner.request.content
            assert response.status_code == (200 if same else 409), response.text
    meta = (await api.client.get(f"{API}/trials/{trial_id}", headers=observer)).json()
    assert meta["received_seqs"] == [{"first": 0, "last": 9}]
    with api.db() as s:
        assert count_rows(s, SampleChunkRow) == {"sample_chunks": 10}
        stored = s.query(SampleChunkRow.content_hash).filter(SampleChunkRow.seq == 9).scalar()
    assert stored == winner.json()["content_hash"]


async def test_binary_with_velocity_and_fsm(api: Api) -> None:
    trial_id, device, _other, observer = await _recording(api)
    body = binary_chunk(
        1.5, 100.0, [1.0, 2.0, 3.0], [4.0, 5.0, 6.0], [0.5, 0.25, 0.125], [0, -1, 2]
    )
    url = f"{API}/device/trials/{trial_id}/chunks/0"
    assert (await api.client.put(url, content=body, headers=device | BINARY)).status_code == 201
    as_json = chunk(3, t0=1.5, angle=1.0) | {
        "grf": [4.0, 5.0, 6.0],
        "thigh_velocity_deg_s": [0.5, 0.25, 0.125],
        "fsm_mode": ["walk", None, "stair_ascent"],
    }
    assert (await api.client.put(url, json=as_json, headers=device)).status_code == 200
    samples = (await api.client.get(f"{API}/trials/{trial_id}/samples", headers=observer)).json()
    assert samples["time_s"] == pytest.approx([1.5, 1.51, 1.52])
    assert samples["thigh_velocity_deg_s"] == [0.5, 0.25, 0.125]
    assert samples["fsm_mode"] == ["walk", None, "stair_ascent"]


INF_BODY = b'{"t0": 0, "sample_rate_hz": 100, "thigh_angle_deg": [1], "grf": [Infinity]}'
BAD: list[tuple[str, dict[str, Any], str]] = [
    ("0", {"json": chunk() | {"grf": [1.0]}}, "same length"),
    ("0", {"json": chunk(0)}, "empty"),
    ("0", {"content": b'{"t0": 0, "sample_rate_hz": 100, "thigh_angle_deg": [NaN], "grf": [1]}'},
     "finite"),
    ("0", {"content": INF_BODY},
     "finite"),
    ("0", {"json": chunk(angle=178.0)}, "outside [-90, 180]"),
    ("0", {"json": chunk(angle=-91.0)}, "outside [-90, 180]"),
    ("-1", {"json": chunk()}, "seq must be 0 or more"),
    ("1", {"json": chunk() | {"sample_rate_hz": 200.0}}, "records at 100 Hz"),
    ("0", {"json": chunk() | {"sample_rate_hz": 0}}, "greater than 0"),
    ("0", {"json": chunk() | {"fsm_mode": ["run"] * 5}}, "'fsm_mode.0'"),
    ("0", {"json": chunk() | {"extra": 1}}, "not a known field"),
    ("0", {"json": {"t0": 0}}, "'sample_rate_hz' is required"),
    ("0", {"content": b"{", "headers": JSON}, "not valid JSON"),
    ("0", {"content": b"EXO2" + bytes(21), "headers": BINARY}, "must start with"),
    ("0", {"content": b"EXO1", "headers": BINARY}, "header alone"),
    ("0", {"content": binary_chunk(0, 100, [1.0], [1.0])[:-2], "headers": BINARY}, "needs exactly"),
    ("0", {"content": binary_chunk(0, 100, [1.0], [1.0], fsm_codes=[7]), "headers": BINARY},
     "is not a mode"),
    ("0", {"content": binary_chunk(0, 100, [float("nan")], [1.0]), "headers": BINARY},
     "non-finite"),
]  # fmt: skip


async def test_bad_payloads_are_refused_and_write_nothing(api: Api) -> None:
    trial_id, device, _other, _observer = await _recording(api)
    url = f"{API}/device/trials/{trial_id}/chunks"
    # Seq 0 sets the trial's rate (100 Hz); the cases below try other seqs.
    assert (await api.client.put(f"{url}/0", json=chunk(), headers=device)).status_code == 201
    with api.db() as s:
        before = count_rows(s, SampleChunkRow)
    problems = []
    for seq, kwargs, words in BAD:
        request = dict(kwargs)
        request["headers"] = device | request.get("headers", JSON)
        seq_used = "7" if seq == "0" else seq
        response = await api.client.put(f"{url}/{seq_used}", **request)
        detail = response.json().get("detail", "")
        if response.status_code != 422 or words not in detail or not detail.endswith("."):
            problems.append(f"{seq} {kwargs}: {response.status_code} {detail}")
    wrong_type = await api.client.put(
        f"{url}/7", content=b"x", headers=device | {"Content-Type": "text/plain"}
    )
    assert wrong_type.status_code == 415
    assert "text/plain" in wrong_type.json()["detail"]
    assert not problems, "\n".join(problems)
    with api.db() as s:
        assert count_rows(s, SampleChunkRow) == before


async def test_a_chunk_far_from_the_trials_newest_in_seq_or_time_is_refused(api: Api) -> None:
    """Issue 17 low findings: one chunk at seq 2**31 - 1 made a trial unevaluable and
    unexportable for good (a gap no device fills); chunks stamped 1970 and in the year 33658
    were taken into one trial."""
    trial_id, device, _other, _observer = await _recording(api)
    url = f"{API}/device/trials/{trial_id}/chunks"
    now = 1_798_070_000.0  # 2026, epoch seconds as the device client stamps them
    first = await api.client.put(f"{url}/0", json=chunk(t0=now), headers=device)
    assert first.status_code == 201, first.text
    with api.db() as s:
        before = count_rows(s, SampleChunkRow)
    refused = {
        "far seq": await api.client.put(f"{url}/{2**31 - 1}", json=chunk(t0=now), headers=device),
        "seq 10001": await api.client.put(f"{url}/10001", json=chunk(t0=now), headers=device),
        "1970": await api.client.put(f"{url}/1", json=chunk(t0=0.0), headers=device),
        "year 33658": await api.client.put(f"{url}/1", json=chunk(t0=1e12), headers=device),
    }
    details = {k: (r.status_code, r.json()["detail"]) for k, r in refused.items()}
    assert {k: code for k, (code, _) in details.items()} == dict.fromkeys(refused, 422)
    assert "seq 2147483647 is more than 10000 past its newest chunk, seq 0" in details["far seq"][1]
    assert "more than 24 h from the trial's newest chunk" in details["1970"][1]
    assert "is not a plausible time" in details["year 33658"][1]
    with api.db() as s:
        assert count_rows(s, SampleChunkRow) == before  # nothing of them stored
    # Within the window, in order or not, and re-sends of old seqs, all still go in.
    for seq in (10_000, 5, 1):
        ok = await api.client.put(f"{url}/{seq}", json=chunk(t0=now + seq * 0.05), headers=device)
        assert ok.status_code == 201, ok.text
    again = await api.client.put(f"{url}/0", json=chunk(t0=now), headers=device)
    assert again.status_code == 200


async def test_a_device_streaming_is_stamped_seen_once_a_second_not_once_a_batch(api: Api) -> None:
    """``last_seen_at`` is for "online" (90 s); an UPDATE per batch bought nothing."""
    from sqlalchemy import event

    from exotune.server.api.ingest import Ingestion
    from exotune.server.services.ingest import TOUCH_EVERY_S

    trial_id, device, _other, _observer = await _recording(api)
    url = f"{API}/device/trials/{trial_id}/chunks"
    assert (await api.client.put(f"{url}/0", json=chunk(), headers=device)).status_code == 201
    writer = Ingestion.of_app(api.app.state).writer
    stamps: list[str] = []

    def seen(_conn: Any, _cursor: Any, statement: str, *_: Any) -> None:
        if statement.lstrip().upper().startswith("UPDATE DEVICES"):
            stamps.append(statement)

    engine = writer._write_engine
    event.listen(engine, "before_cursor_execute", seen)
    try:
        loop = asyncio.get_running_loop()
        started = loop.time()
        for seq in range(1, 6):
            answer = await api.client.put(f"{url}/{seq}", json=chunk(t0=seq * 0.05), headers=device)
            assert answer.status_code == 201, answer.text
        quick = loop.time() - started < TOUCH_EVERY_S
        await asyncio.sleep(TOUCH_EVERY_S)
        answer = await api.client.put(f"{url}/6", json=chunk(t0=0.3), headers=device)
        assert answer.status_code == 201
    finally:
        event.remove(engine, "before_cursor_execute", seen)
    if quick:  # five chunks within the second after chunk 0's stamp: none stamped again
        assert len(stamps) == 1  # chunk 6's, a second later
    else:
        assert 1 <= len(stamps) <= 3


def _writer_chunk(device_id: int, trial_id: int, seq: int, *, variant: int, rate: float) -> Any:
    """A device's chunk for the writer, of seq ``seq``; ``variant`` changes its samples."""
    import numpy as np

    from exotune.server.services import ingest
    from exotune.server.services.chunk_store import DeviceChunk
    from exotune.server.services.chunks import ChunkData

    angle = np.arange(5, dtype=np.float32) + np.float32(10 + variant)
    columns = {"thigh_angle_deg": angle, "grf": np.ones(5, dtype=np.float32)}
    data = ChunkData(t0_s=seq * 0.05, sample_rate_hz=rate, columns=columns)
    return DeviceChunk(device_id, trial_id, seq, ingest.encode(data, seq=seq))


def _outcome(decision: Any) -> tuple[Any, ...]:
    """What a device is told of a decision (the time it was stored aside)."""
    from exotune.server.errors import AppError

    if isinstance(decision, AppError):
        return (decision.status_code, decision.message)
    stored, created = decision
    return (201 if created else 200, stored.seq, stored.content_hash, stored.n_samples)


async def test_the_optimistic_first_attempt_decides_as_the_look_up_would(api: Api) -> None:
    """Every batch the writer stores (first without looking up stored seqs) is answered as
    the look-up's way answers it in the same state: new, re-sent, conflicting, refused,
    duplicated within the batch, in a stopped trial, another device's trial, no trial."""
    from hypothesis import HealthCheck, given
    from hypothesis import settings as hypothesis_settings
    from hypothesis import strategies as st

    from exotune.server.api.ingest import Ingestion
    from exotune.server.db.models import TrialRow
    from exotune.server.services.chunk_store import store_device_chunks

    with api.db() as s:
        device, _token = make_device(s)
        other, _other_token = make_device(s)
        user = make_user(s, role="observer")
        trials = [make_recording_trial(s, device=device, user=user).id for _ in range(2)]
        stopped = make_recording_trial(s, device=device, user=user)
        foreign = make_recording_trial(s, device=other, user=user).id
        trials += [stopped.id, foreign, 99_999]
        device_id = device.id
    writer = Ingestion.of_app(api.app.state).writer
    stopped_id = trials[2]

    one = st.tuples(
        st.sampled_from(range(len(trials))),
        st.integers(0, 6),  # seq
        st.integers(0, 1),  # which samples
        st.sampled_from([100.0, 100.0, 100.0, 200.0]),
    )

    @hypothesis_settings(
        max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow]
    )
    @given(batches=st.lists(st.lists(one, min_size=1, max_size=6), min_size=1, max_size=4))
    def check(batches: list[list[tuple[int, int, int, float]]]) -> None:
        for batch in batches:
            chunks = [
                _writer_chunk(device_id, trials[t], seq, variant=v, rate=rate)
                for t, seq, v, rate in batch
            ]
            with writer.engine.connect() as conn:  # the look-up's way, undone
                if writer.is_sqlite:
                    conn.exec_driver_sql("BEGIN IMMEDIATE")
                expected = [_outcome(d) for d in store_device_chunks(conn, chunks)]
                conn.rollback()
            got = [_outcome(d) for d in writer.store_many(chunks)]
            assert got == expected
        with api.db() as s:  # the trial stopped after its first batches
            s.query(TrialRow).filter(TrialRow.id == stopped_id).update({"status": "stopped"})

    check()


async def test_new_chunks_are_stored_without_looking_up_stored_seqs(api: Api) -> None:
    """The optimistic attempt: a batch of new chunks costs no look-up of stored seqs; a
    batch with a re-sent one is rolled back and decided with it (nothing stored twice)."""
    from sqlalchemy import event

    from exotune.server.api.ingest import Ingestion

    with api.db() as s:
        device, _token = make_device(s)
        trial_id = make_recording_trial(s, device=device, user=make_user(s)).id
        device_id = device.id
    writer = Ingestion.of_app(api.app.state).writer
    statements: list[str] = []

    def seen(_conn: Any, _cursor: Any, statement: str, *_: Any) -> None:
        statements.append(statement)

    def store(*seqs: int) -> list[Any]:
        statements.clear()
        batch = [_writer_chunk(device_id, trial_id, q, variant=0, rate=100.0) for q in seqs]
        return [_outcome(d)[0] for d in writer.store_many(batch)]

    assert store(0) == [201]  # the trial's first chunk claims its rate: decided the usual way
    event.listen(writer._write_engine, "before_cursor_execute", seen)
    try:
        assert store(1, 2, 3) == [201, 201, 201]
        assert not [q for q in statements if "FROM (VALUES" in q]
        assert store(2, 4) == [200, 201]
        assert [q for q in statements if "FROM (VALUES" in q]
    finally:
        event.remove(writer._write_engine, "before_cursor_execute", seen)
    with api.db() as s:
        assert count_rows(s, SampleChunkRow) == {"sample_chunks": 5}
