"""Shadow messages on the live socket: one per stored chunk, the candidate's offline modes.

A simulated device streams a trial through HTTP; the trial's live socket carries, beside
each ``chunk``, a ``shadow`` message with the run's candidate's mode per sample. Their
modes, joined, are the offline replay of the whole stored trial (core) with the frozen GRF
reference. After the chunks, the trial is stopped: its ``trial`` message comes after every
shadow message the worker sent (the test waits until the worker is idle first), so a
missing message is seen, not waited for.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy import event
from starlette.testclient import TestClient, WebSocketTestSession

from exotune.server.app import create_app
from exotune.server.db.engine import transaction
from exotune.server.db.models import PersonalizationRunRow
from exotune.server.schemas.trials import ChunkIn
from exotune.server.services import chunks
from exotune.server.services.shadow import ShadowService
from exotune.server.settings import Settings

from .helpers import API
from .shadow_world import (
    BAD,
    GOOD,
    World,
    chunk_bodies,
    make_world,
    shadow_modes,
    unthrottled,
    wait_until_idle,
)


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    app = create_app(unthrottled(settings), migrate=True)
    with TestClient(app) as running:
        yield running


def _world(client: TestClient, **kwargs: Any) -> World:
    with transaction(client.app.state.sessions) as s:  # type: ignore[attr-defined]
        return make_world(s, **kwargs)


def _stream(client: TestClient, world: World, seqs: list[int]) -> None:
    bodies = chunk_bodies()
    for seq in seqs:
        url = f"{API}/device/trials/{world.trial_id}/chunks/{seq}"
        answer = client.put(url, json=bodies[seq], headers=world.device)
        assert answer.status_code == 201, answer.text


def _until_stopped(client: TestClient, ws: WebSocketTestSession, world: World) -> list[dict]:
    """Wait for the worker, stop the trial; every message before its ``trial`` message."""
    wait_until_idle(client.app)
    stopped = client.post(f"{API}/trials/{world.trial_id}/stop", headers=world.clinician)
    assert stopped.status_code == 200, stopped.text
    messages = []
    while (message := ws.receive_json())["type"] != "trial":
        messages.append(message)
    return messages


def _shadow(messages: list[dict]) -> list[dict]:
    return [m for m in messages if m["type"] == "shadow"]


def _joined_modes(shadow: list[dict]) -> list[str]:
    return [mode for m in sorted(shadow, key=lambda m: m["seq"]) for mode in m["fsm_mode"]]


@pytest.mark.parametrize("candidate", [GOOD, BAD], ids=["good", "bad"])
def test_each_chunk_has_a_shadow_message_with_the_candidates_offline_modes(
    client: TestClient, candidate: Any
) -> None:
    world = _world(client, candidate=candidate)
    n_chunks = len(chunk_bodies())
    with client.websocket_connect(
        f"{API}/trials/{world.trial_id}/live", headers=world.clinician
    ) as ws:
        assert ws.receive_json()["type"] == "hello"
        _stream(client, world, list(range(n_chunks)))
        messages = _until_stopped(client, ws, world)
    shadow = _shadow(messages)
    assert sorted(m["seq"] for m in shadow) == list(range(n_chunks))
    bodies = chunk_bodies()
    for m in shadow:
        body = bodies[m["seq"]]
        assert m["trial_id"] == world.trial_id
        assert (m["set_id"], m["step"]) == (world.candidate_id, 1)
        assert (m["t0_s"], m["sample_rate_hz"]) == (body["t0"], body["sample_rate_hz"])
        assert m["n_samples"] == len(body["grf"]) == len(m["fsm_mode"])
    assert _joined_modes(shadow) == shadow_modes(candidate)


def test_the_two_candidates_bands_differ() -> None:
    """So that the test above tells the candidate's modes from another set's."""
    assert shadow_modes(GOOD) != shadow_modes(BAD)


@pytest.mark.parametrize(
    "kwargs", [{"candidate": None}, {"run_status": "ended"}], ids=["no-candidate", "ended-run"]
)
def test_no_shadow_message_without_an_active_run_with_a_candidate(
    client: TestClient, kwargs: dict[str, Any]
) -> None:
    world = _world(client, **kwargs)
    with client.websocket_connect(
        f"{API}/trials/{world.trial_id}/live", headers=world.clinician
    ) as ws:
        assert ws.receive_json()["type"] == "hello"
        _stream(client, world, list(range(12)))
        messages = _until_stopped(client, ws, world)
    assert [m["type"] for m in messages] == ["chunk"] * 12
    assert _shadow(messages) == []


def test_chunks_out_of_order_wait_for_their_predecessors(client: TestClient) -> None:
    world = _world(client)
    n = len(chunk_bodies())
    order = list(range(n))
    for a, b in ((1, 2), (7, 10), (30, 31), (40, 44)):  # swapped pairs, some far apart
        order[a], order[b] = order[b], order[a]
    with client.websocket_connect(
        f"{API}/trials/{world.trial_id}/live", headers=world.clinician
    ) as ws:
        assert ws.receive_json()["type"] == "hello"
        _stream(client, world, order)
        messages = _until_stopped(client, ws, world)
    shadow = _shadow(messages)
    assert sorted(m["seq"] for m in shadow) == list(range(n))
    assert _joined_modes(shadow) == shadow_modes(GOOD)


def test_after_a_restart_the_replay_is_rebuilt_from_the_stored_chunks(settings: Settings) -> None:
    n = len(chunk_bodies())
    half = n // 2
    with TestClient(create_app(unthrottled(settings), migrate=True)) as first:
        world = _world(first)
        _stream(first, world, list(range(half)))
        wait_until_idle(first.app)
    with TestClient(create_app(unthrottled(settings), migrate=True)) as second:  # a new process
        path = f"{API}/trials/{world.trial_id}/live"
        with second.websocket_connect(path, headers=world.clinician) as ws:
            assert ws.receive_json()["type"] == "hello"
            _stream(second, world, list(range(half, n)))
            messages = _until_stopped(second, ws, world)
    shadow = _shadow(messages)
    assert sorted(m["seq"] for m in shadow) == list(range(half, n))
    offset = sum(len(b["grf"]) for b in chunk_bodies()[:half])
    assert _joined_modes(shadow) == shadow_modes(GOOD)[offset:]


def test_a_label_change_or_the_stop_sends_scoreboard_to_the_session_s_watchers(
    client: TestClient,
) -> None:
    world = _world(client)
    url = f"{API}/trials/{world.trial_id}/labels"
    with client.websocket_connect(
        f"{API}/trials/{world.trial_id}/live", headers=world.clinician
    ) as ws:
        assert ws.receive_json()["type"] == "hello"
        body = {"t_s": 1001.0, "mode": "sit", "client_id": "n-1"}
        created = client.post(url, json=body, headers=world.clinician)
        assert created.status_code == 201, created.text
        assert ws.receive_json()["type"] == "label"
        assert ws.receive_json() == {"type": "scoreboard", "run_id": world.run_id}
        label_id = created.json()["id"]
        patched = client.patch(
            f"{API}/labels/{label_id}", json={"mode": "walk"}, headers=world.clinician
        )
        assert patched.status_code == 200
        assert ws.receive_json()["type"] == "label"
        assert ws.receive_json() == {"type": "scoreboard", "run_id": world.run_id}
        assert client.delete(f"{API}/labels/{label_id}", headers=world.clinician).status_code == 204
        assert ws.receive_json()["type"] == "label"
        assert ws.receive_json() == {"type": "scoreboard", "run_id": world.run_id}
        stopped = client.post(f"{API}/trials/{world.trial_id}/stop", headers=world.clinician)
        assert stopped.status_code == 200
        assert ws.receive_json()["type"] == "trial"
        assert ws.receive_json() == {"type": "scoreboard", "run_id": world.run_id}


def test_a_chunk_read_back_before_its_own_hand_over_is_sent_when_that_comes(
    client: TestClient,
) -> None:
    """Ingestion commits, then hands over: the worker may read a chunk back in between."""
    world = _world(client)
    app: Any = client.app
    service = app.state.shadow
    with client.websocket_connect(
        f"{API}/trials/{world.trial_id}/live", headers=world.clinician
    ) as ws:
        assert ws.receive_json()["type"] == "hello"
        _stream(client, world, list(range(10)))
        app.state.shadow = None  # chunk 10 is stored, its hand-over has not come yet
        _stream(client, world, [10])
        app.state.shadow = service
        _stream(client, world, [11])  # the worker reads 10 back to replay 11
        wait_until_idle(app)
        data = chunks.from_json(ChunkIn.model_validate(chunk_bodies()[10]))
        service.submit(world.trial_id, 10, data, app.state.live_hub)  # the hand-over, late
        messages = _until_stopped(client, ws, world)
    shadow = _shadow(messages)
    assert sorted(m["seq"] for m in shadow) == list(range(12))
    assert [m["seq"] for m in shadow][-1] == 10  # sent when its hand-over came
    assert _joined_modes(shadow) == shadow_modes(GOOD)[: 12 * len(chunk_bodies()[0]["grf"])]


class _Recorded:
    """A hub that keeps what the shadow worker publishes (the test reads it, no socket)."""

    def __init__(self) -> None:
        self.messages: list[tuple[int, dict[str, Any]]] = []

    def publish(self, trial_id: int, message: dict[str, Any]) -> None:
        self.messages.append((trial_id, message))


def test_a_trial_without_an_active_run_costs_no_lookup_and_its_run_is_seen_once_it_starts(
    client: TestClient,
) -> None:
    """The common case: no personalization run. Its chunks are not queued, its run is not
    looked up per trial; once the run is active, the next chunks get shadow messages."""
    app: Any = client.app
    world = _world(client, run_status="ended")
    now = [1000.0]
    service = ShadowService(app.state.sessions, clock=lambda: now[0])
    hub = _Recorded()
    bodies = [chunks.from_json(ChunkIn.model_validate(b)) for b in chunk_bodies()]
    _stream(client, world, list(range(12)))  # stored: the replay reads them back
    wait_until_idle(app)  # the app's own worker is done with them
    lookups: list[str] = []

    def seen(_conn: Any, _cursor: Any, statement: str, *_: Any) -> None:
        if "threshold_sets" in statement:  # lookup_candidate's join, one per trial
            lookups.append(statement)

    event.listen(app.state.engine, "before_cursor_execute", seen)
    try:
        service.submit(world.trial_id, 0, bodies[0], hub)  # type: ignore[arg-type]
        _until(service.idle)  # its session is learned, and that no run of it is active
        for seq in range(1, 6):
            now[0] += 5.0  # past every cache
            _until(lambda: service._active_until > now[0])  # the worker read them again
            service.submit(world.trial_id, seq, bodies[seq], hub)  # type: ignore[arg-type]
            assert service.idle()  # not even queued
        assert lookups == []
        assert hub.messages == []

        with transaction(app.state.sessions) as s:
            s.get(PersonalizationRunRow, world.run_id).status = "active"  # type: ignore[union-attr]
        now[0] += 5.0
        _until(lambda: service._active_until > now[0])
        for seq in range(6, 12):
            service.submit(world.trial_id, seq, bodies[seq], hub)  # type: ignore[arg-type]
        _until(lambda: service.idle() and len(hub.messages) >= 6)
    finally:
        event.remove(app.state.engine, "before_cursor_execute", seen)
        service.stop()
    assert len(lookups) == 1  # the trial's candidate, once (cached for REFRESH_S)
    shadow = [m for _, m in hub.messages if m["type"] == "shadow"]
    assert [m["seq"] for m in shadow] == list(range(6, 12))
    per_chunk = len(chunk_bodies()[0]["grf"])
    assert _joined_modes(shadow) == shadow_modes(GOOD)[6 * per_chunk : 12 * per_chunk]


def _until(done: Any, *, limit_s: float = 30.0) -> None:
    deadline = time.monotonic() + limit_s
    while not done():
        assert time.monotonic() < deadline, "the shadow worker did not get there"
        time.sleep(0.01)
