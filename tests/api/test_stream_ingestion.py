"""The device chunk stream (``WebSocket /device/stream``): the PUT's answers, frame by frame.

SQLite and PostgreSQL (the ``settings`` fixture), through Starlette's TestClient.
"""

from __future__ import annotations

import json
import math
import random
import re
import struct
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from sqlalchemy import select, update
from starlette.testclient import TestClient, WebSocketTestSession
from starlette.websockets import WebSocketDisconnect

from exotune.device.frames import STREAM_PATH, encode_frame
from exotune.server.api import stream as stream_api
from exotune.server.app import create_app
from exotune.server.db.engine import transaction
from exotune.server.db.models import SampleChunkRow, TrialRow
from exotune.server.services.chunk_store import MAX_SEQ_AHEAD
from exotune.server.settings import Settings

from .factories import make_device, make_recording_trial, make_token, make_user
from .helpers import API, bearer
from .trialdata import binary_chunk

BINARY = {"Content-Type": "application/octet-stream"}
IN_FORCE = json.dumps({"threshold_set_id": 3, "document_hash": "ab" * 32, "single_trial": False})


def chunk(n: int = 5, *, t0: float = 0.0, angle: float = 10.0, **extra: Any) -> dict[str, Any]:
    """A small valid JSON chunk."""
    return {
        "t0": t0,
        "sample_rate_hz": 100.0,
        "thigh_angle_deg": [angle + i for i in range(n)],
        "grf": [1.0] * n,
    } | extra


@dataclass
class World:
    client: TestClient
    trial_id: int
    device_id: int
    device: dict[str, str]
    other_trial_id: int
    other: dict[str, str]
    user: dict[str, str]
    admin: dict[str, str]


@pytest.fixture
def world(settings: Settings) -> Iterator[World]:
    with TestClient(create_app(settings, migrate=True)) as client:
        with transaction(client.app.state.sessions) as s:  # type: ignore[attr-defined]
            user = make_user(s, role="observer")
            admin = make_user(s, role="admin")
            device, token = make_device(s)
            other, other_token = make_device(s)
            trial = make_recording_trial(s, device=device, user=user)
            other_trial = make_recording_trial(s, device=other, user=user)
            made = World(
                client,
                trial.id,
                device.id,
                bearer(token),
                other_trial.id,
                bearer(other_token),
                bearer(make_token(s, user)),
                bearer(make_token(s, admin)),
            )
        yield made


def send(ws: WebSocketTestSession, trial_id: int, seq: int, body: Any, **kw: Any) -> None:
    """Send one chunk: a dict or raw JSON bytes as a text frame, EXO1 bytes as binary."""
    if isinstance(body, dict):
        ws.send_text(json.dumps(body | {"trial_id": trial_id, "seq": seq}))
    elif body.startswith(b"{"):
        ws.send_text(f'{{"trial_id": {trial_id}, "seq": {seq}, ' + body[1:].decode())
    else:
        ws.send_bytes(encode_frame(trial_id, seq, body, kw.get("in_force")))


def put(w: World, trial_id: int, seq: int, body: Any, headers: dict[str, str]) -> dict[str, Any]:
    """The PUT of the same chunk, as an ack would say it."""
    url = f"{API}/device/trials/{trial_id}/chunks/{seq}"
    if isinstance(body, dict):
        response = w.client.put(url, json=body, headers=headers)
    elif body.startswith(b"{"):
        response = w.client.put(
            url, content=body, headers=headers | {"Content-Type": "application/json"}
        )
    else:
        response = w.client.put(url, content=body, headers=headers | BINARY)
    return {"status": response.status_code, **response.json()}


def closed(ws: WebSocketTestSession) -> WebSocketDisconnect:
    with pytest.raises(WebSocketDisconnect) as caught:
        ws.receive_json()
    return caught.value


def test_stream_answers_as_put_does(world: World) -> None:
    w, t = world, world.trial_id
    with w.client.websocket_connect(API + "/device/stream", headers=w.device) as ws:
        send(ws, t, 0, chunk())
        first = ws.receive_json()
        assert first["status"] == 201, first
        assert first["type"] == "ack"
        assert (first["trial_id"], first["seq"]) == (t, 0)
        assert first["n_samples"] == 5
        assert len(first["content_hash"]) == 64
        send(ws, t, 0, binary_chunk(0.0, 100.0, [10.0 + i for i in range(5)], [1.0] * 5))
        again = ws.receive_json()
        assert again["status"] == 200
        assert again["content_hash"] == first["content_hash"]
        send(ws, t, 0, chunk(angle=11.0))
        conflict = ws.receive_json()
        assert conflict["status"] == 409
        assert "different samples" in conflict["detail"]
        send(ws, w.other_trial_id, 0, chunk())
        assert ws.receive_json()["status"] == 403
        send(ws, 99_999, 0, chunk())
        missing = ws.receive_json()
        assert missing["status"] == 404
        assert "no trial with id 99999" in missing["detail"]
        send(ws, t, 1, chunk(n=5) | {"grf": [1.0]})
        ragged = ws.receive_json()
        assert ragged["status"] == 422
        assert "same length" in ragged["detail"]
        send(ws, t, 1, binary_chunk(0, 100, [float("nan")], [1.0]))
        assert "non-finite" in ws.receive_json()["detail"]
        send(ws, t, 1, chunk(angle=178.0))
        assert "outside [-90, 180]" in ws.receive_json()["detail"]
        send(ws, t, MAX_SEQ_AHEAD + 1, chunk())
        gap = ws.receive_json()
        assert gap["status"] == 422
        assert "number chunks consecutively" in gap["detail"]
        send(ws, t, 1, binary_chunk(0.05, 100.0, [1.0], [1.0]), in_force=IN_FORCE)
        assert ws.receive_json()["status"] == 201
        send(ws, t, 2, binary_chunk(0.06, 100.0, [1.0], [1.0]), in_force="{")
        bad_in_force = ws.receive_json()
        assert bad_in_force["status"] == 422
        assert "X-Exotune-Thresholds-In-Force" in (bad_in_force["detail"])
        with transaction(w.client.app.state.sessions) as s:  # type: ignore[attr-defined]
            s.execute(update(TrialRow).where(TrialRow.id == t).values(status="stopped"))
        send(ws, t, 2, chunk(t0=0.1))
        stopped = ws.receive_json()
        assert stopped["status"] == 409
        assert "stopped" in stopped["detail"]
        send(ws, t, 0, chunk())
        assert ws.receive_json()["status"] == 200  # a re-send is answered after the stop
    with transaction(w.client.app.state.sessions) as s:  # type: ignore[attr-defined]
        rows = s.execute(
            select(SampleChunkRow.seq, SampleChunkRow.thresholds_in_force).order_by("seq")
        ).all()
    assert [r.seq for r in rows] == [0, 1]
    assert rows[1].thresholds_in_force == json.loads(IN_FORCE)


def test_pipelined_frames_are_acked_in_order_after_commit(world: World) -> None:
    w, t = world, world.trial_id
    frames = 40  # within one second's allowance of the device (50, then 429)
    with w.client.websocket_connect(API + "/device/stream", headers=w.device) as ws:
        for seq in range(frames):
            body = binary_chunk(seq * 0.05, 100.0, [float(seq)] * 5, [1.0] * 5)
            send(ws, t, seq if seq != 20 else 30_000, body)  # one refused in the middle
        acks = [ws.receive_json() for _ in range(frames)]
    assert [a["seq"] for a in acks] == [s if s != 20 else 30_000 for s in range(frames)]
    assert [a["status"] for a in acks] == [201] * 20 + [422] + [201] * 19
    with transaction(w.client.app.state.sessions) as s:  # type: ignore[attr-defined]
        stored = s.scalars(select(SampleChunkRow.seq).where(SampleChunkRow.trial_id == t)).all()
    assert sorted(stored) == [s for s in range(frames) if s != 20]


def test_the_socket_refuses_anything_but_a_device_token(world: World) -> None:
    w = world
    for headers in ({}, bearer("not-a-token"), w.user):
        with w.client.websocket_connect(API + "/device/stream", headers=headers) as ws:
            refusal = closed(ws)
        assert refusal.code == 4401, headers
        assert "device" in refusal.reason, refusal.reason


def test_a_rotated_token_is_refused_on_the_open_socket(
    world: World, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(stream_api, "RECHECK_S", 0.0)  # check before every batch
    w, t = world, world.trial_id
    with w.client.websocket_connect(API + "/device/stream", headers=w.device) as ws:
        send(ws, t, 0, chunk())
        assert ws.receive_json()["status"] == 201
        rotated = w.client.post(f"{API}/devices/{w.device_id}/rotate-token", headers=w.admin)
        assert rotated.status_code == 200, rotated.text
        send(ws, t, 1, chunk(t0=0.05))
        refusal = closed(ws)
    assert refusal.code == 4401
    assert "rotated" in refusal.reason
    with w.client.websocket_connect(API + "/device/stream", headers=w.device) as ws:
        assert closed(ws).code == 4401
    with transaction(w.client.app.state.sessions) as s:  # type: ignore[attr-defined]
        assert s.scalars(select(SampleChunkRow.seq)).all() == [0]


def test_unreadable_and_oversized_frames(settings: Settings) -> None:
    settings = settings.model_copy(update={"max_body_bytes": 1024})
    with TestClient(create_app(settings, migrate=True)) as client:
        with transaction(client.app.state.sessions) as s:  # type: ignore[attr-defined]
            device, token = make_device(s)
            trial_id = make_recording_trial(s, device=device, user=make_user(s)).id
        with client.websocket_connect(API + "/device/stream", headers=bearer(token)) as ws:
            send(ws, trial_id, 0, binary_chunk(0.0, 100.0, [1.0] * 300, [1.0] * 300))
            too_big = ws.receive_json()
            assert too_big["status"] == 413, too_big
            assert "at most 1024 bytes" in too_big["detail"]
            send(ws, trial_id, 0, binary_chunk(0.0, 100.0, [1.0], [1.0]))
            assert ws.receive_json()["status"] == 201  # the socket goes on
            ws.send_bytes(b"EXS2" + bytes(20))
            refusal = closed(ws)
        assert refusal.code == 1007
        assert "EXS1" in refusal.reason
        with client.websocket_connect(API + "/device/stream", headers=bearer(token)) as ws:
            ws.send_text('{"seq": "1"}')
            assert closed(ws).code == 1007


# --- The same chunks through PUT and through the stream -----------------------------------


def _bodies(rng: random.Random) -> list[tuple[int, Any]]:
    """A random sequence of (seq, body): re-sends, conflicts, gaps, bad payloads, both forms."""
    out: list[tuple[int, Any]] = []
    for _ in range(24):
        seq = rng.choice([0, 1, 2, 3, 4, 5, 6, 7, 2 * MAX_SEQ_AHEAD, -1])
        angle = rng.choice([10.0, 11.0])
        t0 = seq * 0.05 if seq >= 0 else 0.0
        kind = rng.choice(["json", "binary", "ragged", "nan", "rate", "range", "extra"])
        body: Any = {
            "json": chunk(t0=t0, angle=angle),
            "binary": binary_chunk(t0, 100.0, [angle + i for i in range(5)], [1.0] * 5),
            "ragged": chunk(t0=t0) | {"grf": [1.0]},
            "nan": b'{"t0": 0, "sample_rate_hz": 100, "thigh_angle_deg": [NaN], "grf": [1]}',
            "rate": chunk(t0=t0, angle=angle) | {"sample_rate_hz": 200.0},
            "range": chunk(t0=t0, angle=178.0),
            "extra": chunk(t0=t0) | {"extra": 1},
        }[kind]
        if seq < 0 and isinstance(body, bytes) and not body.startswith(b"{"):
            body = chunk()  # a binary frame's seq is unsigned
        out.append((seq, body))
    return out


def _same(answer: dict[str, Any]) -> dict[str, Any]:
    """An answer without what differs between two trials: their ids and the receive time."""
    kept = {k: v for k, v in answer.items() if k not in ("type", "trial_id", "seq", "received_at")}
    if "detail" in kept:
        kept["detail"] = re.sub(r"(?i)(trial (with id )?)\d+", r"\1T", kept["detail"])
    return kept


def _rows(w: World, trial_id: int) -> list[tuple[Any, ...]]:
    with transaction(w.client.app.state.sessions) as s:  # type: ignore[attr-defined]
        rows = s.execute(
            select(
                SampleChunkRow.seq,
                SampleChunkRow.n_samples,
                SampleChunkRow.t0_s,
                SampleChunkRow.sample_rate_hz,
                SampleChunkRow.columns,
                SampleChunkRow.payload,
                SampleChunkRow.content_hash,
            )
            .where(SampleChunkRow.trial_id == trial_id)
            .order_by(SampleChunkRow.seq)
        ).all()
    return [tuple(r) for r in rows]


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_put_and_stream_store_the_same_and_answer_the_same(world: World, seed: int) -> None:
    w = world
    bodies = _bodies(random.Random(seed))
    by_put = [_same(put(w, w.trial_id, seq, body, w.device)) for seq, body in bodies]
    by_stream = []
    with w.client.websocket_connect(API + "/device/stream", headers=w.other) as ws:
        for seq, body in bodies:
            send(ws, w.other_trial_id, seq, body)
            by_stream.append(_same(ws.receive_json()))
    assert by_stream == by_put
    assert _rows(w, w.other_trial_id) == _rows(w, w.trial_id)
    assert _rows(w, w.trial_id), "the sequence stored nothing"


def test_frame_layout_is_as_documented() -> None:
    body = binary_chunk(0.0, 100.0, [1.0], [2.0])
    frame = encode_frame(7, 9, body, '{"a": 1}')
    assert frame[:4] == b"EXS1"
    assert struct.unpack_from("<IIH", frame, 4) == (7, 9, 8)
    assert frame[14:22] == b'{"a": 1}'
    assert frame[22:] == body
    assert STREAM_PATH == API + "/device/stream"
    assert not math.isnan(struct.unpack_from("<d", body, 8)[0])


# --- Two processes' writers racing for one seq ---------------------------------------------


def test_two_writers_racing_for_the_same_seqs_store_each_once(settings: Settings) -> None:
    """Two processes' group-committing writers (two engines on one database) race for the
    same seqs: each seq is stored once, and the loser is answered by the hash (200 or 409).

    On PostgreSQL the loser's INSERT waits on the unique key, fails (IntegrityError) once
    the winner commits, and its batch is decided again; on SQLite the write lock orders them.
    """
    from exotune.server.api.ingest import parse_chunk
    from exotune.server.db.engine import make_engine
    from exotune.server.services import ingest
    from exotune.server.services.chunk_store import DeviceChunk

    with TestClient(create_app(settings, migrate=True)) as client:
        with transaction(client.app.state.sessions) as s:  # type: ignore[attr-defined]
            device, _token = make_device(s)
            trial_id = make_recording_trial(s, device=device, user=make_user(s)).id
            device_id = device.id
        engines = [make_engine(settings), make_engine(settings)]
        writers = [ingest.ChunkWriter(engine, settings) for engine in engines]
        try:

            def batch(angle: float) -> list[DeviceChunk]:
                return [
                    DeviceChunk(
                        device_id,
                        trial_id,
                        seq,
                        ingest.encode(
                            parse_chunk(
                                "application/octet-stream",
                                binary_chunk(seq * 0.05, 100.0, [angle + seq] * 5, [1.0] * 5),
                            ),
                            seq=seq,
                        ),
                    )
                    for seq in range(20)
                ]

            mine, same, other = batch(10.0), batch(10.0), batch(20.0)
            barrier = threading.Barrier(3)
            results: dict[str, Any] = {}

            def race(name: str, writer: ingest.ChunkWriter, chunks: list[DeviceChunk]) -> None:
                barrier.wait()
                results[name] = writer.store_many(chunks)

            threads = [
                threading.Thread(target=race, args=("a", writers[0], mine)),
                threading.Thread(target=race, args=("b", writers[1], same)),
                threading.Thread(target=race, args=("c", writers[1], other)),
            ]
            for thread in threads:
                thread.start()
            for thread in threads:
                thread.join(timeout=60)
        finally:
            for engine in engines:
                engine.dispose()
        with transaction(client.app.state.sessions) as s:  # type: ignore[attr-defined]
            rows = s.execute(
                select(SampleChunkRow.seq, SampleChunkRow.content_hash).where(
                    SampleChunkRow.trial_id == trial_id
                )
            ).all()
    assert sorted(r.seq for r in rows) == list(range(20))  # each seq once
    stored = {r.seq: r.content_hash for r in rows}
    for seq in range(20):
        answers = {name: results[name][seq] for name in "abc"}
        created = [n for n, d in answers.items() if isinstance(d, tuple) and d[1]]
        assert len(created) == 1, answers  # one winner per seq
        for name, decision in answers.items():
            sent = {"a": mine, "b": same, "c": other}[name][seq].encoded.content_hash
            if sent == stored[seq]:
                assert isinstance(decision, tuple), decision  # 201 or 200
            else:
                assert getattr(decision, "status_code", None) == 409, decision


def test_a_device_over_its_allowance_gets_429_acks_with_retry_after(settings: Settings) -> None:
    settings = settings.model_copy(update={"ingest_max_chunks_per_s_per_device": 2.0})
    with TestClient(create_app(settings, migrate=True)) as client:
        with transaction(client.app.state.sessions) as s:  # type: ignore[attr-defined]
            device, token = make_device(s)
            trial_id = make_recording_trial(s, device=device, user=make_user(s)).id
        with client.websocket_connect(API + "/device/stream", headers=bearer(token)) as ws:
            for seq in range(4):
                send(ws, trial_id, seq, chunk(t0=seq * 0.05))
            acks = [ws.receive_json() for _ in range(4)]
    assert [a["status"] for a in acks] == [201, 201, 429, 429]
    assert acks[2]["retry_after_s"] >= 1
    assert "faster than 2 per second" in acks[2]["detail"]
