"""Labels: idempotent by client_id, corrected times, edit history, soft delete, revision."""

from __future__ import annotations

from datetime import datetime

import pytest
from sqlalchemy import select

from exotune.core.types import Mode
from exotune.server.db.models import (
    AuditEventRow,
    LabelEditRow,
    LabelRow,
    TrialRow,
    UserRow,
    VisitSessionRow,
)
from exotune.server.schemas.labels import LabelCreate
from exotune.server.services import labels

from .factories import count_rows, make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .trialdata import trial_csv

pytestmark = pytest.mark.anyio


async def _trial(api: Api) -> tuple[int, dict[str, str]]:
    with api.db() as s:
        user = make_user(s, role="observer")
        visit = VisitSessionRow(subject_id=make_subject(s).id, created_by=user.id)
        s.add(visit)
        s.flush()
        trial = TrialRow(session_id=visit.id, number=1, status="recording")
        s.add(trial)
        s.flush()
        return trial.id, bearer(make_token(s, user))


def _revision(api: Api, trial_id: int) -> int:
    with api.db() as s:
        return s.get_one(TrialRow, trial_id).label_revision


async def test_idempotent_create_and_conflicting_client_id(api: Api) -> None:
    trial_id, headers = await _trial(api)
    url = f"{API}/trials/{trial_id}/labels"
    body = {"t_s": 12.5, "mode": "sit", "client_id": "c-1", "latency_correction_s": 0.3}
    first = await api.client.post(url, json=body, headers=headers)
    assert first.status_code == 201, first.text
    label = first.json()
    assert label["pressed_t_s"] == 12.5
    assert label["corrected_t_s"] == pytest.approx(12.2)
    retry = await api.client.post(url, json=body, headers=headers)
    assert retry.status_code == 200
    assert retry.json() == label
    with api.db() as s:
        before = count_rows(s, LabelRow, LabelEditRow, AuditEventRow)
    clash = await api.client.post(url, json=body | {"mode": "walk"}, headers=headers)
    assert clash.status_code == 409
    assert "'c-1'" in clash.json()["detail"]
    with api.db() as s:
        assert count_rows(s, LabelRow, LabelEditRow, AuditEventRow) == before
    default = await api.client.post(
        url, json={"t_s": 3.0, "mode": "walk", "client_id": "c-0"}, headers=headers
    )
    assert default.status_code == 201
    assert default.json()["corrected_t_s"] == 3.0
    listed = (await api.client.get(url, headers=headers)).json()
    assert [x["client_id"] for x in listed] == ["c-0", "c-1"]  # by corrected time
    assert _revision(api, trial_id) == 2
    unknown = await api.client.post(f"{API}/trials/99999/labels", json=body, headers=headers)
    assert unknown.status_code == 404


async def test_edit_history_revision_and_soft_delete(api: Api) -> None:
    trial_id, headers = await _trial(api)
    url = f"{API}/trials/{trial_id}/labels"
    made = await api.client.post(
        url, json={"t_s": 10.0, "mode": "sit", "client_id": "a"}, headers=headers
    )
    label_id = made.json()["id"]
    edited = await api.client.patch(
        f"{API}/labels/{label_id}",
        json={"mode": "stair_ascent", "latency_correction_s": 0.5},
        headers=headers,
    )
    assert edited.status_code == 200, edited.text
    assert edited.json()["mode"] == "stair_ascent"
    assert edited.json()["corrected_t_s"] == 9.5
    same = await api.client.patch(f"{API}/labels/{label_id}", json={"t_s": 10.0}, headers=headers)
    assert same.status_code == 200
    assert _revision(api, trial_id) == 2
    null = await api.client.patch(f"{API}/labels/{label_id}", json={"mode": None}, headers=headers)
    assert null.status_code == 422
    assert "mode cannot be null" in null.json()["detail"]

    deleted = await api.client.delete(f"{API}/labels/{label_id}", headers=headers)
    assert deleted.status_code == 204
    assert (await api.client.delete(f"{API}/labels/{label_id}", headers=headers)).status_code == 204
    assert (await api.client.get(url, headers=headers)).json() == []
    assert _revision(api, trial_id) == 3
    gone = await api.client.patch(f"{API}/labels/{label_id}", json={"t_s": 1.0}, headers=headers)
    assert gone.status_code == 409
    retry = await api.client.post(
        url, json={"t_s": 10.0, "mode": "sit", "client_id": "a"}, headers=headers
    )
    assert retry.status_code == 409
    assert "was deleted" in retry.json()["detail"]

    with api.db() as s:
        edits = s.query(LabelEditRow).filter_by(label_id=label_id).order_by(LabelEditRow.id).all()
        actions = [
            a
            for (a,) in s.query(AuditEventRow.action)
            .filter_by(entity_type="label")
            .order_by(AuditEventRow.id)
        ]
    assert [e.before is None for e in edits] == [True, False, False]
    assert edits[1].before["mode"] == "sit"
    assert edits[1].after["mode"] == "stair_ascent"
    assert edits[2].after["deleted"] is True
    assert actions == ["label.created", "label.updated", "label.deleted"]
    missing = await api.client.patch(f"{API}/labels/99999", json={"t_s": 1.0}, headers=headers)
    assert missing.status_code == 404


async def test_history_lists_creation_edits_and_deletion_oldest_first(api: Api) -> None:
    trial_id, headers = await _trial(api)
    with api.db() as s:
        editor = make_user(s, role="clinician", email="editor@clinic.example")
        editor_headers = bearer(make_token(s, editor))
    made = await api.client.post(
        f"{API}/trials/{trial_id}/labels",
        json={"t_s": 10.0, "mode": "sit", "client_id": "h"},
        headers=headers,
    )
    label = made.json()
    url = f"{API}/labels/{label['id']}"
    await api.client.patch(url, json={"t_s": 11.0}, headers=editor_headers)
    await api.client.delete(url, headers=editor_headers)

    with api.db() as s:
        before = count_rows(s, LabelRow, LabelEditRow, AuditEventRow)
    history = await api.client.get(f"{url}/history", headers=headers)
    assert history.status_code == 200, history.text
    entries = history.json()
    with api.db() as s:
        assert count_rows(s, LabelRow, LabelEditRow, AuditEventRow) == before
    assert [e["action"] for e in entries] == ["created", "updated", "deleted"]
    assert set(entries[0]) == {"at", "action", "actor_id", "actor_email", "before", "after"}
    assert [e["actor_id"] for e in entries] == [label["created_by"], editor.id, editor.id]
    assert entries[0]["actor_email"].startswith("observer-")
    assert [e["actor_email"] for e in entries[1:]] == ["editor@clinic.example"] * 2
    assert entries[0]["before"] is None
    assert entries[0]["after"]["pressed_t_s"] == 10.0
    assert entries[1]["before"] == entries[0]["after"]
    assert entries[1]["after"]["pressed_t_s"] == 11.0
    assert (entries[2]["before"]["deleted"], entries[2]["after"]["deleted"]) == (False, True)
    times = [datetime.fromisoformat(e["at"]) for e in entries]
    assert times == sorted(times)

    missing = await api.client.get(f"{API}/labels/99999/history", headers=headers)
    assert missing.status_code == 404
    assert missing.json() == {"detail": "There is no label with id 99999."}


async def test_imported_labels_have_their_creation_in_the_history(api: Api) -> None:
    with api.db() as s:
        user = make_user(s, role="observer", email="importer@clinic.example")
        headers = bearer(make_token(s, user))
        subject_id = make_subject(s, code="SIM-001").id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    imported = await api.client.post(
        f"{API}/sessions/{visit.json()['id']}/trials/import",
        files={"file": ("h.csv", trial_csv("SIM-001").encode())},
        headers=headers,
    )
    assert imported.status_code == 201, imported.text
    labels = (
        await api.client.get(
            f"{API}/trials/{imported.json()['trials'][0]['id']}/labels", headers=headers
        )
    ).json()
    entries = (
        await api.client.get(f"{API}/labels/{labels[1]['id']}/history", headers=headers)
    ).json()
    assert [(e["action"], e["actor_email"], e["before"]) for e in entries] == [
        ("created", "importer@clinic.example", None)
    ]
    assert entries[0]["after"]["client_id"] == "import-1"
    assert entries[0]["after"]["t_s"] == labels[1]["corrected_t_s"]


async def test_a_label_without_a_stored_creation_gets_one_from_its_first_edit(api: Api) -> None:
    trial_id, headers = await _trial(api)
    with api.db() as s:  # as imports stored labels before they recorded the creation
        label = LabelRow(
            trial_id=trial_id,
            client_id="old",
            mode="walk",
            pressed_t_s=2.0,
            t_s=2.0,
            created_by=None,
        )
        s.add(label)
        s.flush()
        label_id = label.id
    untouched = (await api.client.get(f"{API}/labels/{label_id}/history", headers=headers)).json()
    assert [(e["action"], e["actor_id"], e["after"]["t_s"]) for e in untouched] == [
        ("created", None, 2.0)
    ]
    await api.client.patch(f"{API}/labels/{label_id}", json={"t_s": 3.0}, headers=headers)
    entries = (await api.client.get(f"{API}/labels/{label_id}/history", headers=headers)).json()
    assert [e["action"] for e in entries] == ["created", "updated"]
    assert entries[0]["after"]["pressed_t_s"] == 2.0
    assert entries[0]["after"] == entries[1]["before"]
    assert entries[1]["after"]["pressed_t_s"] == 3.0


async def test_include_deleted_lists_deleted_labels_too(api: Api) -> None:
    trial_id, headers = await _trial(api)
    url = f"{API}/trials/{trial_id}/labels"
    ids = []
    for t_s, client_id in [(5.0, "late"), (1.0, "early")]:
        made = await api.client.post(
            url, json={"t_s": t_s, "mode": "walk", "client_id": client_id}, headers=headers
        )
        ids.append(made.json()["id"])
    assert (await api.client.delete(f"{API}/labels/{ids[0]}", headers=headers)).status_code == 204

    default = (await api.client.get(url, headers=headers)).json()
    assert [x["client_id"] for x in default] == ["early"]
    explicit = (
        await api.client.get(url, params={"include_deleted": "false"}, headers=headers)
    ).json()
    assert explicit == default
    everything = await api.client.get(url, params={"include_deleted": "true"}, headers=headers)
    assert everything.status_code == 200
    rows = everything.json()
    assert [(x["client_id"], x["deleted_at"] is not None) for x in rows] == [
        ("early", False),
        ("late", True),
    ]
    bad = await api.client.get(url, params={"include_deleted": "perhaps"}, headers=headers)
    assert bad.status_code == 422
    assert "query parameter 'include_deleted'" in bad.json()["detail"]
    unknown = await api.client.get(
        f"{API}/trials/99999/labels", params={"include_deleted": "true"}, headers=headers
    )
    assert unknown.status_code == 404
    assert unknown.json() == {"detail": "There is no trial with id 99999."}


async def test_a_label_is_stored_only_with_its_history_and_audit_entry(api: Api) -> None:
    """The label is inserted in a savepoint after the request's reads: a failure of a later
    write of the same request (a busy database) must take the label back too. (On SQLite the
    savepoint used to start a transaction of its own, which its RELEASE committed.)"""
    trial_id, _ = await _trial(api)
    with api.db() as s:
        user_id = s.scalars(select(UserRow.id)).one()
    before = _revision(api, trial_id)

    def label_then_fail() -> None:
        with api.db() as s:
            s.execute(select(TrialRow.id))  # the request's reads come first, as a route's do
            _, created = labels.create_label(
                s,
                trial_id=trial_id,
                label_in=LabelCreate(client_id="half-done", mode=Mode.SIT, t_s=2.0),
                user_id=user_id,
                actor="observer@clinic.example",
            )
            assert created
            s.flush()
            raise RuntimeError("the next write found the database busy")

    with pytest.raises(RuntimeError):
        label_then_fail()
    with api.db() as s:
        assert count_rows(s, LabelRow, LabelEditRow) == {"labels": 0, "label_edits": 0}
        assert (
            s.scalars(select(AuditEventRow).where(AuditEventRow.action == "label.created")).all()
            == []
        )
    assert _revision(api, trial_id) == before
