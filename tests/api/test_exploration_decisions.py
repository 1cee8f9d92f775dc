"""Exploration grants end with the decisions they depended on (issue 19 review, findings 2, 4).

On SQLite and PostgreSQL, through HTTP: rejecting the set ends its pending or in-force grant
(``revoked``, by the rejecting clinician), approving any set of the subject ends its grants
(``expired``: the approved set changed), the twin never serves a rejected set or one signed
beside another approved set, and a pending grant that no trial took within
``EXOTUNE_EXPLORATION_PENDING_TTL_S`` expires. Racing a trial start (2 and 8 requests at once),
a decision never leaves its set in force.
"""

from __future__ import annotations

import asyncio
import time
from datetime import timedelta
from typing import Any

import pytest
from pydantic import ValidationError
from sqlalchemy import select, update

from exotune.server.db.base import utcnow
from exotune.server.db.models import DeviceRow, ExplorationGrantRow, ThresholdSetRow
from exotune.server.settings import Settings

from .factories import PASSWORD
from .helpers import API, Api, acknowledging
from .test_exploration import World, _audit, _explore, _on, _twin, _world, serving

pytestmark = pytest.mark.anyio

REJECTED = "threshold set rejected"
CHANGED = "the approved set changed"


async def _start(api: Api, world: World) -> Any:
    return await api.client.post(f"{API}/sessions/{world.session_id}/trials", headers=world.signer)


async def _reject(api: Api, world: World, headers: dict[str, str] | None = None) -> Any:
    return await api.client.post(
        f"{API}/threshold-sets/{world.proposed['id']}/reject",
        json={"reason": "not this one"},
        headers=headers or world.signer,
    )


async def _propose(api: Api, world: World, w_sd: float) -> dict[str, Any]:
    answer = await api.client.post(
        f"{API}/subjects/{world.subject_id}/threshold-sets",
        json={"thresholds": {"W-SD": w_sd}},
        headers=world.proposer,
    )
    assert answer.status_code == 201, answer.text
    return dict(answer.json())


async def _approve(api: Api, world: World, row: dict[str, Any]) -> Any:
    return await api.client.post(
        f"{API}/threshold-sets/{row['id']}/approve",
        json={"password": PASSWORD, "meaning": "approved for use"} | acknowledging(row),
        headers=world.signer | {"If-Match": f'"{row["version"]}"'},
    )


async def _shown(api: Api, world: World, grant_id: int) -> Any:
    return await api.client.get(f"{API}/exploration-grants/{grant_id}", headers=world.signer)


def _stored(api: Api, grant_id: int) -> tuple[str, str | None]:
    with api.db() as s:
        found = s.get_one(ExplorationGrantRow, grant_id)
        return found.status, found.end_reason


def _device_id(api: Api, world: World) -> int:
    with api.db() as s:
        return s.scalars(select(DeviceRow.id).where(DeviceRow.serial == world.serial)).one()


def _listen(api: Api) -> list[frozenset[int]]:
    heard: list[frozenset[int]] = []
    api.app.state.twin_hub.add_listener(heard.append)
    return heard


async def test_rejecting_the_set_ends_its_grant_in_force_and_the_device_loses_it(
    settings: Settings,
) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        heard = _listen(api)
        grant = (await _explore(api, world, max_duration_s=120)).json()
        trial = (await _start(api, world)).json()
        assert "exploration" in await _twin(api, world)
        rejected = await _reject(api, world)
        assert rejected.status_code == 200, rejected.text
        assert rejected.json()["status"] == "rejected"
        desired = await _twin(api, world)
        assert "exploration" not in desired
        assert desired["active_trial"]["id"] == trial["id"]  # the trial records on, approved set
        assert desired["threshold_set"]["version"] == 0
        assert _stored(api, grant["id"]) == ("revoked", REJECTED)
        shown = await api.client.get(
            f"{API}/exploration-grants/{grant['id']}", headers=world.signer
        )
        assert (shown.json()["status"], shown.json()["end_reason"]) == ("revoked", REJECTED)
        signer_email = shown.json()["granted_by_email"]
        ended = _audit(api, "exploration.revoked", grant["id"])
        assert ended == [
            (signer_email, {"status": "revoked", "trial_id": trial["id"], "reason": REJECTED})
        ]
        assert frozenset({_device_id(api, world)}) in heard  # the long-poll wakes at once
        await api.client.post(f"{API}/trials/{trial['id']}/stop", headers=world.signer)
        assert _stored(api, grant["id"]) == ("revoked", REJECTED)
        assert _audit(api, "exploration.done", grant["id"]) == []


async def test_rejecting_the_set_ends_its_pending_grant(settings: Settings) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        grant = (await _explore(api, world)).json()
        assert (await _reject(api, world, headers=world.proposer)).status_code == 200
        assert _stored(api, grant["id"]) == ("revoked", REJECTED)
        proposer_email = world.proposed["created_by_email"]
        assert [actor for actor, _ in _audit(api, "exploration.revoked", grant["id"])] == [
            proposer_email
        ]
        assert (await _start(api, world)).status_code == 201
        assert "exploration" not in await _twin(api, world)
        assert _audit(api, "exploration.started", grant["id"]) == []
        again = await _explore(api, world)  # a rejected set is not signed either
        assert again.status_code == 409


async def test_approving_another_set_ends_the_pending_grant(settings: Settings) -> None:
    """Finding 4: X granted beside the defaults; Y approved; the next trial runs Y only."""
    async with serving(_on(settings)) as api:
        world = await _world(api)
        grant = (await _explore(api, world)).json()
        with api.db() as s:
            assert s.get_one(ExplorationGrantRow, grant["id"]).approved_set_id is None
        other = await _propose(api, world, 6.0)
        approved = await _approve(api, world, other)
        assert approved.status_code == 200, approved.text
        assert _stored(api, grant["id"]) == ("expired", CHANGED)
        signer_email = approved.json()["decided_by_email"]
        assert _audit(api, "exploration.expired", grant["id"]) == [
            (signer_email, {"status": "expired", "trial_id": None, "reason": CHANGED})
        ]
        assert (await _start(api, world)).status_code == 201
        desired = await _twin(api, world)
        assert "exploration" not in desired
        assert desired["threshold_set"]["threshold_set_id"] == other["id"]
        assert _audit(api, "exploration.started", grant["id"]) == []


async def test_approving_any_set_ends_a_grant_in_force(settings: Settings) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        heard = _listen(api)
        grant = (await _explore(api, world)).json()
        trial = (await _start(api, world)).json()
        assert "exploration" in await _twin(api, world)
        other = await _propose(api, world, 6.0)
        assert (await _approve(api, world, other)).status_code == 200
        desired = await _twin(api, world)
        assert "exploration" not in desired
        assert desired["threshold_set"]["threshold_set_id"] == other["id"]
        assert _stored(api, grant["id"]) == ("expired", CHANGED)
        assert [after for _, after in _audit(api, "exploration.expired", grant["id"])] == [
            {"status": "expired", "trial_id": trial["id"], "reason": CHANGED}
        ]
        assert frozenset({_device_id(api, world)}) in heard


async def test_the_grant_stores_the_approved_set_and_binds_only_beside_it(
    settings: Settings,
) -> None:
    """Defence in depth: an approved set that changed without ending the grant (here, behind
    the server's back) stops the grant binding, and stops the twin serving it."""
    async with serving(_on(settings)) as api:
        world = await _world(api)
        base = await _propose(api, world, 6.0)
        assert (await _approve(api, world, base)).status_code == 200
        world.proposed = await _propose(api, world, 8.0)
        grant = (await _explore(api, world)).json()
        with api.db() as s:
            assert s.get_one(ExplorationGrantRow, grant["id"]).approved_set_id == base["id"]
            s.execute(  # the approved set is gone, the grant still pending
                update(ThresholdSetRow)
                .where(ThresholdSetRow.id == base["id"])
                .values(status="superseded")
            )
        assert (await _start(api, world)).status_code == 201
        assert "exploration" not in await _twin(api, world)
        assert _stored(api, grant["id"]) == (
            "expired",
            f"not signed: {CHANGED} (set {base['id']} when it was granted, set none: the "
            "defaults now)",
        )


async def test_the_twin_serves_it_only_while_the_set_is_proposed(settings: Settings) -> None:
    """The second guard: a grant left in force (behind the server's back) is not served."""
    async with serving(_on(settings)) as api:
        world = await _world(api)
        grant = (await _explore(api, world)).json()
        await _start(api, world)
        assert "exploration" in await _twin(api, world)
        for status, served in (("rejected", False), ("proposed", True), ("approved", False)):
            with api.db() as s:
                s.execute(
                    update(ThresholdSetRow)
                    .where(ThresholdSetRow.id == world.proposed["id"])
                    .values(status=status)
                )
            if served:  # nothing tells the twin of an edit behind its back: tell it here
                api.app.state.twin_hub.wake_all()
            # A kept twin serving the document is read again within a second (twin_cache).
            deadline = time.monotonic() + 5
            while ("exploration" in await _twin(api, world)) is not served:
                assert time.monotonic() < deadline, status
                await asyncio.sleep(0.1)
        assert _stored(api, grant["id"]) == ("in_force", None)  # a twin read writes nothing


async def test_a_pending_grant_expires_when_no_trial_takes_it_in_time(settings: Settings) -> None:
    assert Settings.model_fields["exploration_pending_ttl_s"].default == 1800
    with pytest.raises(ValidationError, match="exploration_pending_ttl_s"):
        Settings(data_dir=settings.data_dir, exploration_pending_ttl_s=59)
    async with serving(_on(settings, exploration_pending_ttl_s=600)) as api:
        world = await _world(api)
        grant = (await _explore(api, world)).json()
        with api.db() as s:
            stored = s.get_one(ExplorationGrantRow, grant["id"])
            assert stored.bind_before - stored.granted_at == timedelta(seconds=600)
            ago = timedelta(seconds=601)  # granted 601 s ago, as far as the grant knows
            stored.granted_at, stored.bind_before = (
                stored.granted_at - ago,
                stored.bind_before - ago,
            )
        reason = "no trial started within 600 s of the grant (EXOTUNE_EXPLORATION_PENDING_TTL_S)"
        shown = await api.client.get(
            f"{API}/exploration-grants/{grant['id']}", headers=world.signer
        )
        assert (shown.json()["status"], shown.json()["end_reason"]) == ("expired", reason)
        second = await _explore(api, world)  # it no longer blocks another grant
        assert second.status_code == 201, second.text
        assert _stored(api, grant["id"]) == ("expired", reason)
        with api.db() as s:  # the second one is stale too by the time the trial starts
            s.execute(
                update(ExplorationGrantRow)
                .where(ExplorationGrantRow.id == second.json()["id"])
                .values(bind_before=utcnow() - timedelta(seconds=1))
            )
        assert (await _start(api, world)).status_code == 201
        assert "exploration" not in await _twin(api, world)
        status, why = _stored(api, second.json()["id"])
        assert (status, str(why).startswith("no trial started within")) == ("expired", True)
        assert len(_audit(api, "exploration.expired", grant["id"])) == 1
        assert len(_audit(api, "exploration.expired", second.json()["id"])) == 1


async def _race(api: Api, world: World, decision: str, sends: int) -> list[Any]:
    """``sends`` requests at once: half decide on a set, half start a trial."""
    other = await _propose(api, world, 6.0) if decision == "approve" else None

    async def decide() -> Any:
        if other is not None:
            return await _approve(api, world, other)
        return await _reject(api, world)

    calls = [decide() if i % 2 == 0 else _start(api, world) for i in range(sends)]
    return list(await asyncio.gather(*calls))


@pytest.mark.parametrize("decision", ["reject", "approve"])
@pytest.mark.parametrize("sends", [2, 8])
async def test_a_decision_racing_a_trial_start_never_leaves_it_in_force(
    settings: Settings, decision: str, sends: int
) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        grant = (await _explore(api, world)).json()
        answers = await _race(api, world, decision, sends)
        decisions = [a.status_code for a in answers[::2]]
        starts = [a.status_code for a in answers[1::2]]
        assert decisions.count(200) == 1, [a.text for a in answers[::2]]
        assert set(decisions) <= {200, 409, 412}, decisions
        assert set(starts) <= {201, 409}, [a.text for a in answers[1::2]]
        assert 201 in starts
        ended = [
            (action, after["reason"])
            for action in ("exploration.revoked", "exploration.expired", "exploration.done")
            for _, after in _audit(api, action, grant["id"])
        ]
        assert len(ended) == 1, ended  # ended once, by whichever came first
        by_decision = (
            ("exploration.revoked", REJECTED)
            if decision == "reject"
            else ("exploration.expired", CHANGED)
        )
        # Bound first or not, the decision ends it — unless a later trial's start ended it
        # before the decision ran (8 requests: several trials start).
        later_start = ended[0][0] == "exploration.expired" and ended[0][1].endswith(" started")
        assert ended[0] == by_decision or (sends > 2 and later_start), ended
        status, reason = _stored(api, grant["id"])
        assert (f"exploration.{status}", reason) == ended[0]
        assert "exploration" not in await _twin(api, world)
        with api.db() as s:
            in_force = s.scalars(
                select(ExplorationGrantRow.id).where(ExplorationGrantRow.status == "in_force")
            ).all()
        assert in_force == []
