"""Subjects and devices: create, read, change, tokens shown once, rotation, device auth."""

from __future__ import annotations

import pytest
from sqlalchemy import select

from exotune.server.db.models import AuditEventRow, DeviceRow, SubjectRow
from exotune.server.deps import DeviceAuth

from .factories import count_rows, make_device, make_subject, make_token, make_user
from .helpers import API, Api, bearer

pytestmark = pytest.mark.anyio


def headers_for(api: Api, role: str) -> dict[str, str]:
    with api.db() as s:
        return bearer(make_token(s, make_user(s, role=role)))


async def test_subject_lifecycle(api: Api) -> None:
    clinician, observer = headers_for(api, "clinician"), headers_for(api, "observer")
    body = {"code": "S-017", "exo_model": "autonomyo", "height_cm": 180, "weight_kg": 75.5}
    created = await api.client.post(f"{API}/subjects", json=body, headers=clinician)
    assert created.status_code == 201
    subject = created.json()
    assert subject | {"id": 0, "created_at": ""} == {
        "id": 0,
        "code": "S-017",
        "exo_model": "autonomyo",
        "height_cm": 180.0,
        "weight_kg": 75.5,
        "notes": None,
        "created_at": "",
        "last_session_at": None,
        "trial_count": 0,
        "labelled_trial_count": 0,
        "approved_version": None,
        "approved_set_id": None,
        "approved_accuracy": None,
        "proposed_count": 0,
        "last_trial_at": None,
        "accuracy": None,  # no labelled trial to measure on
    }
    url = f"{API}/subjects/{subject['id']}"
    assert (await api.client.get(url, headers=observer)).json() == subject
    changed = await api.client.patch(
        url, json={"weight_kg": None, "notes": "new socket"}, headers=clinician
    )
    assert changed.status_code == 200
    assert changed.json() | {"weight_kg": 75.5, "notes": None} == subject
    with api.db() as s:
        event = s.scalars(
            select(AuditEventRow).where(AuditEventRow.action == "subject.updated")
        ).one()
        assert event.before is not None
        assert event.after is not None
        assert (event.before["weight_kg"], event.after["weight_kg"]) == (75.5, None)
        assert event.entity_id == str(subject["id"])
    same = await api.client.patch(url, json={"notes": "new socket"}, headers=clinician)
    assert same.status_code == 200
    with api.db() as s:  # nothing changed, nothing audited
        assert len(s.scalars(select(AuditEventRow)).all()) == 2


async def test_subject_search_and_missing(api: Api) -> None:
    with api.db() as s:
        for code in ("S-001", "S-002", "P-100", "s_under"):
            make_subject(s, code=code)
    observer = headers_for(api, "observer")
    found = await api.client.get(f"{API}/subjects", params={"q": "s-0"}, headers=observer)
    assert [x["code"] for x in found.json()] == ["S-001", "S-002"]
    underscore = await api.client.get(f"{API}/subjects", params={"q": "_"}, headers=observer)
    assert [x["code"] for x in underscore.json()] == ["s_under"]  # '_' is not a wildcard
    every = await api.client.get(f"{API}/subjects", headers=observer)
    assert len(every.json()) == 4
    missing = await api.client.get(f"{API}/subjects/9999", headers=observer)
    assert missing.status_code == 404
    assert missing.json() == {"detail": "There is no subject with id 9999."}
    patch = await api.client.patch(
        f"{API}/subjects/9999", json={"notes": "x"}, headers=headers_for(api, "clinician")
    )
    assert patch.status_code == 404


async def test_duplicate_code_is_a_conflict(api: Api) -> None:
    clinician = headers_for(api, "clinician")
    with api.db() as s:
        make_subject(s, code="S-001")
        other = make_subject(s, code="S-002")
    again = await api.client.post(
        f"{API}/subjects", json={"code": "S-001", "exo_model": "ewalk"}, headers=clinician
    )
    assert again.status_code == 409
    assert again.json() == {"detail": "A subject with the code 'S-001' already exists."}
    rename = await api.client.patch(
        f"{API}/subjects/{other.id}", json={"code": "S-001"}, headers=clinician
    )
    assert rename.status_code == 409
    with api.db() as s:
        assert s.get(SubjectRow, other.id).code == "S-002"  # type: ignore[union-attr]


@pytest.mark.parametrize("code", ["", "-S1", "S 1", "Søren", "x" * 65, "S/1", "Dr. Who?"])
async def test_bad_codes_are_refused(api: Api, code: str) -> None:
    clinician = headers_for(api, "clinician")
    response = await api.client.post(
        f"{API}/subjects", json={"code": code, "exo_model": "ewalk"}, headers=clinician
    )
    assert response.status_code == 422
    assert response.json() == {
        "detail": "Invalid request: 'code' must be 1 to 64 letters, digits, '.', '_' or '-', "
        "starting with a letter or digit."
    }
    with api.db() as s:
        assert count_rows(s, SubjectRow, AuditEventRow) == {"subjects": 0, "audit_events": 0}


async def test_device_token_is_shown_once_and_rotates(api: Api) -> None:
    admin = headers_for(api, "admin")
    created = await api.client.post(
        f"{API}/devices", json={"serial": "EW-0042", "exo_model": "ewalk"}, headers=admin
    )
    assert created.status_code == 201
    device = created.json()
    first_token = device.pop("token")
    assert len(first_token) >= 43
    listed = await api.client.get(f"{API}/devices", headers=headers_for(api, "observer"))
    twin = {  # a new device: nothing desired, nothing applied, never seen
        "desired_version": None,
        "applied_version": None,
        "in_sync": True,
        "online": False,
        "active_trial": None,
        "last_rejection": None,
        "exploration_desired": None,
        "exploration_reported": None,
    }
    assert listed.json() == [device | twin]
    assert first_token not in listed.text
    assert "token_hash" not in listed.text
    with api.db() as s:
        row = s.get(DeviceRow, device["id"])
        assert row is not None
        assert row.token_hash != first_token
        assert len(row.token_hash) == 64

    # The DeviceAuth dependency, on a route for devices.
    @api.app.get("/_test/device")
    def whoami(device: DeviceAuth) -> dict[str, str]:
        return {"serial": device.serial}

    assert (await api.client.get("/_test/device", headers=bearer(first_token))).json() == {
        "serial": "EW-0042"
    }
    rotated = await api.client.post(f"{API}/devices/{device['id']}/rotate-token", headers=admin)
    assert rotated.status_code == 200
    new_token = rotated.json()["token"]
    assert new_token != first_token
    old = await api.client.get("/_test/device", headers=bearer(first_token))
    assert old.status_code == 401
    assert "rotated" in old.json()["detail"]
    assert (await api.client.get("/_test/device", headers=bearer(new_token))).status_code == 200
    # A user's token is not a device token, and no credentials at all is 401 too.
    assert (await api.client.get("/_test/device", headers=admin)).status_code == 401
    assert (await api.client.get("/_test/device")).status_code == 401
    missing = await api.client.post(f"{API}/devices/999/rotate-token", headers=admin)
    assert missing.status_code == 404


async def test_duplicate_serial_is_a_conflict(api: Api) -> None:
    with api.db() as s:
        make_device(s, serial="AU-1")
    response = await api.client.post(
        f"{API}/devices",
        json={"serial": "AU-1", "exo_model": "autonomyo"},
        headers=headers_for(api, "admin"),
    )
    assert response.status_code == 409
    assert "AU-1" in response.json()["detail"]


@pytest.mark.parametrize(
    ("notes", "char"),
    [("ring\x07bell", "U+0007"), ("a\x00b", "U+0000"), ("gpj.\u202eexe", "U+202E")],
    ids=["BEL", "NUL", "RLO"],
)
async def test_notes_with_invisible_control_characters_are_refused(
    api: Api, notes: str, char: str
) -> None:
    """Issue 17 low finding: notes took BEL, NUL (SQLite) and a right-to-left override."""
    clinician = headers_for(api, "clinician")
    body = {"code": "CTRL-1", "exo_model": "ewalk", "notes": notes}
    response = await api.client.post(f"{API}/subjects", json=body, headers=clinician)
    assert response.status_code == 422
    assert f"invisible control character {char}" in response.json()["detail"]
    with api.db() as s:
        assert count_rows(s, SubjectRow) == {"subjects": 0}
    fine = body | {"notes": "two lines\n\tand a tab; ünïcode 🦿"}
    assert (
        await api.client.post(f"{API}/subjects", json=fine, headers=clinician)
    ).status_code == 201
