"""Exploration trials (issue 19, item 4), on SQLite and PostgreSQL: grant, bind, serve, end.

A clinician signs a proposed set for a session's next trial only; the twin serves its
single-trial document beside the approved set while that trial records; the trial's stop,
a revoke, the time limit and the session's end end it. Off by default.
"""

from __future__ import annotations

import asyncio
import json
import struct
from dataclasses import dataclass
from datetime import timedelta
from typing import Any

import pytest
from sqlalchemy import func, select, update

from exotune.device import document
from exotune.device.chunks import IN_FORCE_HEADER
from exotune.device.state import load_public_key
from exotune.server.db.base import utcnow
from exotune.server.db.models import (
    AuditEventRow,
    ExplorationGrantRow,
    SampleChunkRow,
    ThresholdSetRow,
)
from exotune.server.services import exploration, exploration_end
from exotune.server.settings import Settings

from .factories import PASSWORD, make_device, make_subject, make_token, make_user
from .helpers import API, Api, bearer, serving

pytestmark = pytest.mark.anyio


@dataclass
class World:
    """A proposing and a signing clinician, a subject's session on a device, a proposed set."""

    proposer: dict[str, str]
    signer: dict[str, str]
    subject_id: int
    session_id: int
    device_token: str
    serial: str
    proposed: dict[str, Any]


async def _world(api: Api, *, w_sd: float = 7.5) -> World:
    with api.db() as s:
        proposer = bearer(make_token(s, make_user(s, role="clinician")))
        signer = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s).id
        device, token = make_device(s)
        serial, device_id = device.serial, device.id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id, "device_id": device_id}, headers=signer
    )
    assert visit.status_code == 201, visit.text
    proposed = await api.client.post(
        f"{API}/subjects/{subject_id}/threshold-sets",
        json={"thresholds": {"W-SD": w_sd}},
        headers=proposer,
    )
    assert proposed.status_code == 201, proposed.text
    return World(proposer, signer, subject_id, visit.json()["id"], token, serial, proposed.json())


def _on(settings: Settings, **values: Any) -> Settings:
    return settings.model_copy(update={"exploration_trials": True} | values)


async def _explore(
    api: Api, world: World, *, headers: dict[str, str] | None = None, **body: Any
) -> Any:
    row = world.proposed
    return await api.client.post(
        f"{API}/threshold-sets/{row['id']}/explore",
        json={"session_id": world.session_id, "password": PASSWORD} | body,
        headers=(headers or world.signer) | {"If-Match": f'"{row["version"]}"'},
    )


async def _twin(api: Api, world: World) -> dict[str, Any]:
    answer = await api.client.get(f"{API}/device/state", headers=bearer(world.device_token))
    assert answer.status_code == 200, answer.text
    return dict(answer.json()["desired"])


def _audit(api: Api, action: str, grant_id: int) -> list[Any]:
    with api.db() as s:
        return list(
            s.execute(
                select(AuditEventRow.actor, AuditEventRow.after).where(
                    AuditEventRow.action == action,
                    AuditEventRow.entity_type == "exploration_grant",
                    AuditEventRow.entity_id == str(grant_id),
                )
            )
        )


def _grants(api: Api) -> int:
    with api.db() as s:
        return int(s.scalar(select(func.count()).select_from(ExplorationGrantRow)) or 0)


async def test_off_by_default(settings: Settings) -> None:
    assert Settings.model_fields["exploration_trials"].default is False
    async with serving(settings) as api:
        world = await _world(api)
        answer = await _explore(api, world)
        assert answer.status_code == 403
        assert "EXOTUNE_EXPLORATION_TRIALS=true" in answer.json()["detail"]
        assert _grants(api) == 0
        await api.client.post(f"{API}/sessions/{world.session_id}/trials", headers=world.signer)
        assert "exploration" not in await _twin(api, world)


async def test_a_grant_runs_for_the_next_trial_only_and_ends_at_its_stop(
    settings: Settings,
) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        answer = await _explore(api, world, max_duration_s=120)
        assert answer.status_code == 201, answer.text
        grant = answer.json()
        assert grant["status"] == "pending"
        assert grant["trial_id"] is None
        assert grant["max_duration_s"] == 120
        assert "exploration" not in await _twin(api, world)  # nothing before the trial starts

        started = await api.client.post(
            f"{API}/sessions/{world.session_id}/trials", headers=world.signer
        )
        trial_id = started.json()["id"]
        desired = await _twin(api, world)
        single_doc = desired["exploration"]
        assert desired["threshold_set"]["version"] == 0  # the main document: still the defaults
        assert desired["threshold_set"].get("scope") is None
        key_pem = (await api.client.get(f"{API}/device/signing-key")).json()["pem"]
        key = load_public_key(key_pem.encode())
        single = document.verify_single_trial(
            single_doc, public_key=key, device_serial=world.serial, exo_model="ewalk"
        )
        assert (single.trial_id, single.session_id, single.grant_id) == (
            trial_id,
            world.session_id,
            grant["id"],
        )
        assert single.max_duration_s == 120
        assert single_doc["threshold_set_id"] == world.proposed["id"]
        assert single_doc["thresholds"]["W-SD"] == 7.5
        assert single_doc["meaning"].startswith("for one exploration trial only")
        with pytest.raises(document.DocumentRejected, match="cannot be the device's threshold"):
            document.verify(
                single_doc, public_key=key, device_serial=world.serial, exo_model="ewalk"
            )
        bound = (
            await api.client.get(f"{API}/exploration-grants/{grant['id']}", headers=world.signer)
        ).json()
        assert bound["status"] == "in_force"
        assert bound["trial_id"] == trial_id
        assert bound["document_hash"] == document.document_hash(single_doc)
        not_after = single_doc["scope"]["single_trial"]["not_after"]
        assert bound["not_after"].replace("+00:00", "Z").startswith(not_after[:19])

        stop = await api.client.post(f"{API}/trials/{trial_id}/stop", headers=world.signer)
        assert stop.status_code == 200
        assert "exploration" not in await _twin(api, world)
        ended = (
            await api.client.get(f"{API}/exploration-grants/{grant['id']}", headers=world.signer)
        ).json()
        assert (ended["status"], ended["end_reason"]) == ("done", "the trial stopped")
        # The next trial runs the approved set (here the defaults) only.
        await api.client.post(f"{API}/sessions/{world.session_id}/trials", headers=world.signer)
        assert "exploration" not in await _twin(api, world)
        signer_email = bound["granted_by_email"]
        assert [a for a, _ in _audit(api, "exploration.granted", grant["id"])] == [signer_email]
        assert len(_audit(api, "exploration.started", grant["id"])) == 1
        assert [after["reason"] for _, after in _audit(api, "exploration.done", grant["id"])] == [
            "the trial stopped"
        ]
        with api.db() as s:
            assert s.get_one(ThresholdSetRow, world.proposed["id"]).status == "proposed"


async def test_grant_refusals_say_why(settings: Settings) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        row = world.proposed
        url = f"{API}/threshold-sets/{row['id']}/explore"
        body = {"session_id": world.session_id, "password": PASSWORD}
        no_match = await api.client.post(url, json=body, headers=world.signer)
        assert no_match.status_code == 428
        stale = await api.client.post(url, json=body, headers=world.signer | {"If-Match": '"9"'})
        assert stale.status_code == 412
        assert "current version is 1" in stale.json()["detail"]
        too_long = await _explore(api, world, max_duration_s=901)
        assert too_long.status_code == 422
        too_short = await _explore(api, world, max_duration_s=9)
        assert too_short.status_code == 422
        wrong = await _explore(api, world, password="not it")
        assert wrong.status_code == 403
        unknown = await _explore(api, world, session_id=999_999)
        assert unknown.status_code == 404
        assert _grants(api) == 0

        trial = await api.client.post(
            f"{API}/sessions/{world.session_id}/trials", headers=world.signer
        )
        recording = await _explore(api, world)
        assert recording.status_code == 409
        assert "is recording" in recording.json()["detail"]
        await api.client.post(f"{API}/trials/{trial.json()['id']}/stop", headers=world.signer)

        assert (await _explore(api, world)).status_code == 201
        second = await _explore(api, world)
        assert second.status_code == 409
        assert "pending exploration grant already" in second.json()["detail"]

        other = await _world(api)  # another subject's session
        foreign = await api.client.post(
            url,
            json={"session_id": other.session_id, "password": PASSWORD},
            headers=world.signer | {"If-Match": '"1"'},
        )
        assert foreign.status_code == 409
        assert "another subject" in foreign.json()["detail"]
        ended = await api.client.post(
            f"{API}/sessions/{world.session_id}/end", headers=world.signer
        )
        assert ended.status_code == 200
        closed = await _explore(api, world)
        assert closed.status_code == 409
        assert "has ended" in closed.json()["detail"]
        with api.db() as s:
            (status, reason) = s.execute(
                select(ExplorationGrantRow.status, ExplorationGrantRow.end_reason)
            ).one()
        assert (status, reason) == ("expired", "the session ended")


async def test_an_approved_set_is_not_explored(settings: Settings) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        approved = await api.client.post(
            f"{API}/threshold-sets/{world.proposed['id']}/approve",
            json={"password": PASSWORD, "meaning": "approved for use"}
            | {"approve_despite": world.proposed["metrics"].get("approve_despite") or []},
            headers=world.signer | {"If-Match": '"1"'},
        )
        assert approved.status_code == 200, approved.text
        answer = await _explore(api, world)
        assert answer.status_code == 409
        assert (
            "only a proposed set can be signed for an exploration trial"
            in (answer.json()["detail"])
        )


async def test_four_eyes_the_proposer_does_not_grant(settings: Settings) -> None:
    async with serving(_on(settings, allow_self_approval=False)) as api:
        world = await _world(api)
        answer = await _explore(api, world, headers=world.proposer)
        assert answer.status_code == 403
        assert "must be approved by another clinician" in answer.json()["detail"]
        with api.db() as s:
            refused = list(
                s.scalars(
                    select(AuditEventRow.after).where(
                        AuditEventRow.action == exploration.REFUSED,
                        AuditEventRow.entity_id == str(world.proposed["id"]),
                    )
                )
            )
        assert refused == [{"reason": "the signer proposed it"}]
        assert _grants(api) == 0
        assert (await _explore(api, world)).status_code == 201  # another clinician may


async def test_revoke_ends_it_and_the_twin_drops_it(settings: Settings) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        grant = (await _explore(api, world)).json()
        await api.client.post(f"{API}/sessions/{world.session_id}/trials", headers=world.signer)
        assert "exploration" in await _twin(api, world)
        revoked = await api.client.post(
            f"{API}/exploration-grants/{grant['id']}/revoke", headers=world.signer
        )
        assert revoked.status_code == 200, revoked.text
        assert revoked.json()["status"] == "revoked"
        assert "exploration" not in await _twin(api, world)
        again = await api.client.post(
            f"{API}/exploration-grants/{grant['id']}/revoke", headers=world.signer
        )
        assert again.status_code == 409
        assert "revoked already" in again.json()["detail"]
        assert len(_audit(api, "exploration.revoked", grant["id"])) == 1
        listed = await api.client.get(
            f"{API}/sessions/{world.session_id}/exploration-grants", headers=world.signer
        )
        assert [g["status"] for g in listed.json()] == ["revoked"]


async def test_past_its_time_limit_it_is_no_longer_served(settings: Settings) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        grant = (await _explore(api, world, max_duration_s=10)).json()
        trial = await api.client.post(
            f"{API}/sessions/{world.session_id}/trials", headers=world.signer
        )
        assert "exploration" in await _twin(api, world)
        with api.db() as s:  # the trial started 11 s ago, as far as the grant knows
            s.execute(
                update(ExplorationGrantRow)
                .where(ExplorationGrantRow.id == grant["id"])
                .values(started_at=utcnow() - timedelta(seconds=11))
            )
        # The kept twin expires at not_after by the clock; the clock did not move here.
        api.app.state.twin_hub.wake_all()
        assert "exploration" not in await _twin(api, world)
        shown = (
            await api.client.get(f"{API}/exploration-grants/{grant['id']}", headers=world.signer)
        ).json()
        assert shown["status"] == "expired"
        await api.client.post(f"{API}/trials/{trial.json()['id']}/stop", headers=world.signer)
        with api.db() as s:
            stored = s.get_one(ExplorationGrantRow, grant["id"])
            assert (stored.status, stored.end_reason) == (
                "expired",
                "max_duration_s (10 s) passed before the trial stopped",
            )


def _exo1(n: int, t0: float) -> bytes:
    header = struct.pack("<4sIddB", b"EXO1", n, t0, 100.0, 0)
    return header + struct.pack(f"<{n}f", *([10.0] * n)) + struct.pack(f"<{n}f", *([0.5] * n))


async def test_chunks_store_what_was_in_force(settings: Settings) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        grant = (await _explore(api, world)).json()
        trial = await api.client.post(
            f"{API}/sessions/{world.session_id}/trials", headers=world.signer
        )
        trial_id = trial.json()["id"]
        single_doc = (await _twin(api, world))["exploration"]
        explored = {
            "threshold_set_id": world.proposed["id"],
            "document_hash": document.document_hash(single_doc),
            "single_trial": True,
        }
        device = bearer(world.device_token)
        url = f"{API}/device/trials/{trial_id}/chunks"
        as_json = await api.client.put(
            f"{url}/0",
            json={
                "t0": 1000.0,
                "sample_rate_hz": 100.0,
                "thigh_angle_deg": [10.0, 11.0],
                "grf": [0.5, 0.5],
                "thresholds_in_force": explored,
            },
            headers=device,
        )
        assert as_json.status_code == 201, as_json.text
        approved = {"threshold_set_id": None, "document_hash": "a" * 64, "single_trial": False}
        as_binary = await api.client.put(
            f"{url}/1",
            content=_exo1(3, 1000.02),
            headers=device
            | {"Content-Type": "application/octet-stream", IN_FORCE_HEADER: json.dumps(approved)},
        )
        assert as_binary.status_code == 201, as_binary.text
        unreported = await api.client.put(
            f"{url}/2",
            content=_exo1(2, 1000.05),
            headers=device | {"Content-Type": "application/octet-stream"},
        )
        assert unreported.status_code == 201
        bad = await api.client.put(
            f"{url}/3",
            content=_exo1(2, 1000.07),
            headers=device
            | {"Content-Type": "application/octet-stream", IN_FORCE_HEADER: '{"document_hash": 1}'},
        )
        assert bad.status_code == 422
        assert IN_FORCE_HEADER in bad.json()["detail"]
        with api.db() as s:
            stored = list(
                s.scalars(
                    select(SampleChunkRow.thresholds_in_force)
                    .where(SampleChunkRow.trial_id == trial_id)
                    .order_by(SampleChunkRow.seq)
                )
            )
        assert stored == [explored, approved, None]
        shown = (
            await api.client.get(f"{API}/exploration-grants/{grant['id']}", headers=world.signer)
        ).json()
        assert shown["chunks"] == {"exploration": 1, "other": 1, "unreported": 1}


@pytest.mark.parametrize("sends", [2, 8])
async def test_concurrent_grants_make_one(settings: Settings, sends: int) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        answers = await asyncio.gather(*(_explore(api, world) for _ in range(sends)))
        codes = sorted(a.status_code for a in answers)
        assert codes.count(201) == 1, [(a.status_code, a.text) for a in answers]
        assert set(codes) <= {201, 409}, codes
        assert _grants(api) == 1
        with api.db() as s:
            granted = s.scalar(
                select(func.count())
                .select_from(AuditEventRow)
                .where(AuditEventRow.action == "exploration.granted")
            )
        assert granted == 1


@pytest.mark.parametrize("when", ["pending", "in_force"])
async def test_a_server_started_with_them_off_ends_the_grants_made_while_on(
    settings: Settings, when: str
) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        grant = (await _explore(api, world)).json()
        if when == "in_force":
            await api.client.post(f"{API}/sessions/{world.session_id}/trials", headers=world.signer)
            assert "exploration" in await _twin(api, world)
    async with serving(settings) as api:  # restarted with exploration trials off
        shown = await api.client.get(
            f"{API}/exploration-grants/{grant['id']}", headers=world.signer
        )
        assert shown.status_code == 200, shown.text
        assert (shown.json()["status"], shown.json()["end_reason"]) == (
            "expired",
            exploration_end.TURNED_OFF,
        )
        [(actor, after)] = _audit(api, "exploration.expired", grant["id"])
        assert actor == "system"
        assert after["reason"] == exploration_end.TURNED_OFF
        if when == "pending":  # the next trial does not bind it
            await api.client.post(f"{API}/sessions/{world.session_id}/trials", headers=world.signer)
        assert "exploration" not in await _twin(api, world)
    async with serving(settings) as api:  # nothing more to end: no second entry
        assert len(_audit(api, "exploration.expired", grant["id"])) == 1
