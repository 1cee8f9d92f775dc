"""What the dashboard reads of exploration trials: whether they are on, a grant's set version,
and the device list's single-trial document (served and reported), on SQLite and PostgreSQL.
"""

from __future__ import annotations

import pytest

from exotune.device import document
from exotune.server.settings import Settings

from .factories import make_token, make_user
from .helpers import API, bearer, serving
from .test_exploration import _explore, _on, _twin, _world

pytestmark = pytest.mark.anyio


@pytest.mark.parametrize("enabled", [False, True])
async def test_auth_me_says_whether_exploration_trials_are_on(
    settings: Settings, enabled: bool
) -> None:
    async with serving(_on(settings, exploration_trials=enabled)) as api:
        with api.db() as s:
            observer = bearer(make_token(s, make_user(s, role="observer")))
        me = await api.client.get(f"{API}/auth/me", headers=observer)
        assert me.status_code == 200
        assert me.json()["exploration_trials"] is enabled
        changed = await api.client.patch(
            f"{API}/auth/me", json={"reaction_latency_s": 0.3}, headers=observer
        )
        assert changed.json()["exploration_trials"] is enabled
        listed = await api.client.get(f"{API}/users", headers=observer)
        assert listed.status_code == 403  # (a user object elsewhere does not carry it)


async def test_grants_name_their_set_version_and_the_devices_show_the_trial(
    settings: Settings,
) -> None:
    async with serving(_on(settings)) as api:
        world = await _world(api)
        grant = (await _explore(api, world)).json()
        assert grant["threshold_set_version"] == world.proposed["version"]
        listed = await api.client.get(
            f"{API}/sessions/{world.session_id}/exploration-grants", headers=world.signer
        )
        assert [g["threshold_set_version"] for g in listed.json()] == [world.proposed["version"]]

        async def device() -> dict[str, object]:
            found = await api.client.get(f"{API}/devices", headers=world.signer)
            return next(d for d in found.json() if d["serial"] == world.serial)

        before = await device()
        assert (before["exploration_desired"], before["exploration_reported"]) == (None, None)
        started = await api.client.post(
            f"{API}/sessions/{world.session_id}/trials", headers=world.signer
        )
        trial_id = started.json()["id"]
        single_doc = (await _twin(api, world))["exploration"]
        served = (await device())["exploration_desired"]
        assert served is not None
        assert served == {
            "threshold_set_id": world.proposed["id"],
            "version": world.proposed["version"],
            "trial_id": trial_id,
            "not_after": served["not_after"],
            "document_hash": document.document_hash(single_doc),
        }
        assert (
            served["not_after"]
            .replace("+00:00", "Z")
            .startswith(single_doc["scope"]["single_trial"]["not_after"][:19])
        )
        held = {
            "trial_id": trial_id,
            "threshold_set_id": world.proposed["id"],
            "document_hash": served["document_hash"],
            "status": "in_force",
            "applied_at": "2026-12-14T19:45:13Z",
        }
        report = await api.client.post(
            f"{API}/device/state/reported",
            json={"firmware": "exo-fw 2.1", "exploration": held},
            headers=bearer(world.device_token),
        )
        assert report.status_code == 200, report.text
        reported = (await device())["exploration_reported"]
        assert reported["status"] == "in_force"
        assert reported["threshold_set_id"] == world.proposed["id"]

        await api.client.post(f"{API}/trials/{trial_id}/stop", headers=world.signer)
        after = await device()
        assert after["exploration_desired"] is None  # no longer served: the device reverts
        assert after["exploration_reported"]["status"] == "in_force"  # until it reports again
