"""Sessions: the newest-first list with trial counts, and ending a session."""

from __future__ import annotations

import pytest

from exotune.server.db.models import (
    AuditEventRow,
    LabelRow,
    SampleChunkRow,
    TrialRow,
    VisitSessionRow,
)
from exotune.server.services.audit import format_time

from .factories import count_rows, make_device, make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .trialdata import trial_csv

pytestmark = pytest.mark.anyio

WRITES = (VisitSessionRow, TrialRow, SampleChunkRow, LabelRow, AuditEventRow)


async def _observer(api: Api, role: str = "observer") -> dict[str, str]:
    with api.db() as s:
        return bearer(make_token(s, make_user(s, role=role)))


async def _clinician(api: Api) -> dict[str, str]:
    return await _observer(api, role="clinician")


async def _open(api: Api, headers: dict[str, str], subject_id: int, **extra: int) -> int:
    response = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id, **extra}, headers=headers
    )
    assert response.status_code == 201, response.text
    return int(response.json()["id"])


def _ended_at(api: Api, session_id: int) -> str | None:
    with api.db() as s:
        ended = s.get_one(VisitSessionRow, session_id).ended_at
    return None if ended is None else format_time(ended)


async def test_sessions_are_listed_newest_first_with_subject_device_and_trial_count(
    api: Api,
) -> None:
    headers = await _clinician(api)
    with api.db() as s:
        a, b = make_subject(s, code="S-A").id, make_subject(s, code="S-B").id
        device_id = make_device(s, serial="EW-7")[0].id
    first = await _open(api, headers, a, device_id=device_id)
    second = await _open(api, headers, b)
    third = await _open(api, headers, a)
    for _ in range(2):
        started = await api.client.post(f"{API}/sessions/{first}/trials", headers=headers)
        assert started.status_code == 201

    listed = await api.client.get(f"{API}/sessions", headers=headers)
    assert listed.status_code == 200, listed.text
    rows = listed.json()
    assert [r["id"] for r in rows] == [third, second, first]
    assert set(rows[0]) == {
        "id",
        "subject_id",
        "subject_code",
        "device_id",
        "device_serial",
        "created_by",
        "started_at",
        "ended_at",
        "trial_count",
    }
    by_id = {r["id"]: r for r in rows}
    assert (by_id[first]["subject_code"], by_id[first]["device_serial"]) == ("S-A", "EW-7")
    assert by_id[first]["device_id"] == device_id
    assert (by_id[second]["subject_code"], by_id[second]["device_serial"]) == ("S-B", None)
    assert [by_id[i]["trial_count"] for i in (first, second, third)] == [2, 0, 0]
    assert all(r["ended_at"] is None for r in rows)

    of_a = await api.client.get(f"{API}/sessions", params={"subject_id": a}, headers=headers)
    assert [r["id"] for r in of_a.json()] == [third, first]
    page = await api.client.get(
        f"{API}/sessions", params={"limit": 1, "offset": 1}, headers=headers
    )
    assert [r["id"] for r in page.json()] == [second]
    unknown = await api.client.get(f"{API}/sessions", params={"subject_id": 99999}, headers=headers)
    assert unknown.status_code == 404
    assert unknown.json() == {"detail": "There is no subject with id 99999."}
    too_many = await api.client.get(f"{API}/sessions", params={"limit": 1001}, headers=headers)
    assert too_many.status_code == 422
    assert "query parameter 'limit'" in too_many.json()["detail"]


async def test_a_session_with_a_recording_trial_cannot_end(api: Api) -> None:
    headers = await _observer(api)
    with api.db() as s:
        subject_id = make_subject(s).id
    session_id = await _open(api, headers, subject_id)
    stopped = (await api.client.post(f"{API}/sessions/{session_id}/trials", headers=headers)).json()
    await api.client.post(f"{API}/trials/{stopped['id']}/stop", headers=headers)
    recording = await api.client.post(f"{API}/sessions/{session_id}/trials", headers=headers)
    trial = recording.json()
    assert trial["number"] == 2
    with api.db() as s:
        before = count_rows(s, *WRITES)

    refused = await api.client.post(f"{API}/sessions/{session_id}/end", headers=headers)
    assert refused.status_code == 409
    assert refused.json() == {
        "detail": f"Session {session_id} cannot end while trial 2 (id {trial['id']}) is "
        "recording; stop trial 2 first."
    }
    with api.db() as s:
        assert count_rows(s, *WRITES) == before
    assert _ended_at(api, session_id) is None

    assert (await api.client.post(f"{API}/trials/{trial['id']}/stop", headers=headers)).is_success
    ended = await api.client.post(f"{API}/sessions/{session_id}/end", headers=headers)
    assert ended.status_code == 200, ended.text
    assert [t["status"] for t in ended.json()["trials"]] == ["stopped", "stopped"]


async def test_ending_a_session_is_audited_and_it_then_takes_no_trials(api: Api) -> None:
    headers = await _observer(api)
    with api.db() as s:
        subject_id = make_subject(s, code="SIM-001").id
    session_id = await _open(api, headers, subject_id)
    imported = await api.client.post(
        f"{API}/sessions/{session_id}/trials/import",
        files={"file": ("a.csv", trial_csv("SIM-001", n=300).encode())},
        headers=headers,
    )
    assert imported.status_code == 201  # an imported trial does not keep a session open

    ended = await api.client.post(f"{API}/sessions/{session_id}/end", headers=headers)
    assert ended.status_code == 200, ended.text
    body = ended.json()
    assert body["id"] == session_id
    assert body["ended_at"] is not None
    assert [t["status"] for t in body["trials"]] == ["imported"]
    at = _ended_at(api, session_id)
    assert at is not None
    with api.db() as s:
        event = s.query(AuditEventRow).filter_by(action="session.ended").one()
        assert (event.entity_type, event.entity_id) == ("session", str(session_id))
        assert event.before == {"ended_at": None}
        assert event.after == {"ended_at": at}
        assert event.actor.startswith("observer-")
        before = count_rows(s, *WRITES)

    again = await api.client.post(f"{API}/sessions/{session_id}/end", headers=headers)
    assert again.status_code == 409
    assert again.json() == {"detail": f"Session {session_id} already ended at {at}."}
    refused = {"detail": f"Session {session_id} ended at {at}; open a new session."}
    start = await api.client.post(f"{API}/sessions/{session_id}/trials", headers=headers)
    assert start.status_code == 409
    assert start.json() == refused
    late_import = await api.client.post(
        f"{API}/sessions/{session_id}/trials/import",
        files={"file": ("b.csv", trial_csv("SIM-001", n=300).encode())},
        headers=headers,
    )
    assert late_import.status_code == 409
    assert late_import.json() == refused
    with api.db() as s:
        assert count_rows(s, *WRITES) == before
    assert _ended_at(api, session_id) == at

    listed = (await api.client.get(f"{API}/sessions", headers=headers)).json()
    assert [(r["id"], r["ended_at"] is not None, r["trial_count"]) for r in listed] == [
        (session_id, True, 1)
    ]
    shown = await api.client.get(f"{API}/sessions/{session_id}", headers=headers)
    assert shown.json()["ended_at"] == body["ended_at"]
    new = await _open(api, headers, subject_id)  # the way on: a new session
    assert (await api.client.post(f"{API}/sessions/{new}/trials", headers=headers)).is_success


async def test_ending_an_unknown_session_is_404(api: Api) -> None:
    headers = await _observer(api)
    with api.db() as s:
        before = count_rows(s, AuditEventRow)
    response = await api.client.post(f"{API}/sessions/99999/end", headers=headers)
    assert response.status_code == 404
    assert response.json() == {"detail": "There is no session with id 99999."}
    with api.db() as s:
        assert count_rows(s, AuditEventRow) == before


async def test_a_device_is_in_one_open_session_at_a_time(api: Api) -> None:
    headers = await _clinician(api)
    with api.db() as s:
        a, b = make_subject(s, code="S-A").id, make_subject(s, code="S-B").id
        device_id = make_device(s, serial="EW-8")[0].id
    first = await _open(api, headers, a, device_id=device_id)
    with api.db() as s:
        before = count_rows(s, VisitSessionRow, AuditEventRow)
    second = await api.client.post(
        f"{API}/sessions", json={"subject_id": b, "device_id": device_id}, headers=headers
    )
    assert second.status_code == 409, second.text
    assert second.json()["detail"] == (
        f"Device EW-8 is in session {first} (subject S-A), which has not ended; "
        "end that session first."
    )
    with api.db() as s:
        assert count_rows(s, VisitSessionRow, AuditEventRow) == before  # nothing written
    ended = await api.client.post(f"{API}/sessions/{first}/end", headers=headers)
    assert ended.status_code == 200, ended.text
    await _open(api, headers, b, device_id=device_id)  # now it may


async def test_only_a_clinician_binds_a_device_to_a_subject(api: Api) -> None:
    """Issue 17 #6: the device runs its session subject's thresholds, so who wears it is a
    clinician's decision; an observer may open a session without a device and work in one."""
    observer = await _observer(api)
    with api.db() as s:
        subject = make_subject(s, code="S-BIND").id
        device_id = make_device(s, serial="EW-BIND")[0].id
        before = count_rows(s, *WRITES)
    refused = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject, "device_id": device_id}, headers=observer
    )
    assert refused.status_code == 403, refused.text
    assert refused.json()["detail"] == (
        "Only a clinician may open a session with device EW-BIND: the device will run that "
        "subject's approved thresholds. You are signed in as observer; ask a clinician, or "
        "open the session without a device."
    )
    with api.db() as s:
        assert count_rows(s, *WRITES) == before  # nothing written, not even an audit entry

    await _open(api, observer, subject)  # without a device: fine
    bound = await _open(api, await _clinician(api), subject, device_id=device_id)
    trial = await api.client.post(f"{API}/sessions/{bound}/trials", headers=observer)
    assert trial.status_code == 201, trial.text  # the observer works in the clinician's session
