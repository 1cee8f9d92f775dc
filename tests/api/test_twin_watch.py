"""Which devices a committed change concerns, read from the audit log (push/twin_watch.py).

Each API process follows the audit log to hear of changes other processes and the command
line made; the twin's kept answers (push/twin_cache.py) are only as current as this.
Changes are made through the API, as a clinician or an admin does; what the log says of
them is read with :func:`changes_since`, as the watch does.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass

import pytest

from exotune.server.push.twin_watch import TwinWatch
from exotune.server.schemas.subjects import SubjectUpdate
from exotune.server.services import audit, twin
from exotune.server.services.subjects import update_subject

from .factories import make_device, make_subject, make_token, make_user
from .helpers import API, Api, bearer

pytestmark = pytest.mark.anyio


@dataclass(frozen=True)
class Clinic:
    clinician: dict[str, str]
    admin: dict[str, str]
    subjects: tuple[int, int]
    devices: tuple[int, int]
    tokens: tuple[str, str]


async def _clinic(api: Api) -> Clinic:
    """Two subjects, each in a session on its own device."""
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        admin = bearer(make_token(s, make_user(s, role="admin")))
        subjects = (make_subject(s).id, make_subject(s).id)
        (a, token_a), (b, token_b) = make_device(s), make_device(s)
        devices = (a.id, b.id)
    for subject_id, device_id in zip(subjects, devices, strict=True):
        opened = await api.client.post(
            f"{API}/sessions",
            json={"subject_id": subject_id, "device_id": device_id},
            headers=clinician,
        )
        assert opened.status_code == 201, opened.text
    return Clinic(clinician, admin, subjects, devices, (token_a, token_b))


class Follower:
    """What the watch of one process has seen of the audit log so far."""

    def __init__(self, api: Api) -> None:
        self.api = api
        with api.db() as s:
            self.after_id = twin.audit_watermark(s)

    def changes(self) -> twin.Changes:
        with self.api.db() as s:
            found = twin.changes_since(s, after_id=self.after_id)
        assert found.last_id >= self.after_id
        self.after_id = found.last_id
        return found


async def test_each_change_names_the_devices_it_concerns(api: Api) -> None:
    clinic = await _clinic(api)
    a, b = clinic.devices
    seen = Follower(api)
    assert seen.changes() == twin.Changes(seen.after_id, frozenset())  # nothing new

    sessions = await api.client.get(f"{API}/sessions", headers=clinic.clinician)
    session_of = {row["device_id"]: row["id"] for row in sessions.json()}
    started = await api.client.post(
        f"{API}/sessions/{session_of[a]}/trials", headers=clinic.clinician
    )
    assert started.status_code == 201, started.text
    assert seen.changes().device_ids == {a}

    stopped = await api.client.post(
        f"{API}/trials/{started.json()['id']}/stop", headers=clinic.clinician
    )
    assert stopped.status_code == 200, stopped.text
    assert seen.changes().device_ids == {a}

    renamed = await api.client.patch(
        f"{API}/subjects/{clinic.subjects[1]}",
        json={"code": "RENAMED-01"},
        headers=clinic.clinician,
    )
    assert renamed.status_code == 200, renamed.text
    assert seen.changes().device_ids == {b}  # the document names the code

    proposed = await api.client.post(
        f"{API}/subjects/{clinic.subjects[0]}/threshold-sets",
        json={"thresholds": {"W-SD": 8.0}},
        headers=clinic.clinician,
    )
    assert proposed.status_code == 201, proposed.text
    assert seen.changes().device_ids == {a}  # a proposal changes nothing served; harmless

    rotated = await api.client.post(f"{API}/devices/{b}/rotate-token", headers=clinic.admin)
    assert rotated.status_code == 200, rotated.text
    assert seen.changes().device_ids == {b}  # its token: the kept one is checked again

    ended = await api.client.post(f"{API}/sessions/{session_of[b]}/end", headers=clinic.clinician)
    assert ended.status_code == 200, ended.text
    assert seen.changes().device_ids == {b}

    made = await api.client.post(
        f"{API}/users",
        json={
            "email": "new.observer@clinic.example",
            "role": "observer",
            "password": "amber kettle moss window",
        },
        headers=clinic.admin,
    )
    assert made.status_code == 201, made.text
    assert seen.changes().device_ids == frozenset()  # a user concerns no device


async def test_an_entry_of_an_unknown_kind_concerns_every_device(api: Api) -> None:
    await _clinic(api)
    seen = Follower(api)
    with api.db() as s:
        audit.record(s, actor="system", action="future.thing", entity_type="future", entity_id=1)
    assert seen.changes().every_device
    with api.db() as s:
        audit.record(s, actor="system", action="device.odd", entity_type="device", entity_id="x")
    assert seen.changes().every_device  # an id that is not a number: nobody can tell


async def test_a_burst_of_changes_concerns_every_device(
    api: Api, monkeypatch: pytest.MonkeyPatch
) -> None:
    clinic = await _clinic(api)
    seen = Follower(api)
    monkeypatch.setattr(twin, "MAX_CHANGES", 3)
    for k in range(5):
        changed = await api.client.patch(
            f"{API}/subjects/{clinic.subjects[0]}",
            json={"notes": f"n{k}"},
            headers=clinic.clinician,
        )
        assert changed.status_code == 200, changed.text
    burst = seen.changes()
    assert burst.every_device
    with api.db() as s:
        assert burst.last_id == twin.audit_watermark(s)  # all of them taken at once
    assert seen.changes() == twin.Changes(burst.last_id, frozenset())


async def test_the_watch_wakes_a_long_poll_for_a_change_nobody_notified(api: Api) -> None:
    clinic = await _clinic(api)
    device = bearer(clinic.tokens[0])
    held = (await api.client.get(f"{API}/device/state", headers=device)).headers["ETag"]
    waiting = asyncio.create_task(
        api.client.get(
            f"{API}/device/state", params={"wait": 30}, headers=device | {"If-None-Match": held}
        )
    )
    await asyncio.sleep(0.2)
    with api.db() as s:  # as the command line would, in its own process: no notification
        update_subject(
            s,
            subject_id=clinic.subjects[0],
            changes=SubjectUpdate(code="CLI-RENAMED"),
            actor="cli:test",
        )
    woken = await asyncio.wait_for(waiting, timeout=10)
    assert woken.status_code == 200
    assert woken.json()["desired"]["threshold_set"]["subject_code"] == "CLI-RENAMED"


async def test_the_first_look_at_the_log_has_every_kept_twin_read_again(api: Api) -> None:
    # A twin kept before the log was first read (or while it could not be) may predate a
    # change that the watermark then covers: the first look wakes every device.
    hub = api.app.state.twin_hub
    await api.app.state.twin_watch.stop()  # the app's own: only this one looks
    watch = TwinWatch(api.app.state.sessions, hub, api.app.state.twin_cache, interval_s=60)
    before = hub.epoch
    await watch.tick()
    assert hub.epoch == before + 1
    await watch.tick()  # later looks wake only the devices that entries concern
    assert hub.epoch == before + 1
