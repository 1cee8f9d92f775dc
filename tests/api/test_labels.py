"""Labels: idempotent by client_id, corrected times, edit history, soft delete, revision."""

from __future__ import annotations

import pytest

from exotune.server.db.models import AuditEvent, Label, LabelEdit, Trial, VisitSession

from .factories import count_rows, make_subject, make_token, make_user
from .helpers import API, Api, bearer

pytestmark = pytest.mark.anyio


async def _trial(api: Api) -> tuple[int, dict[str, str]]:
    with api.db() as s:
        user = make_user(s, role="observer")
        visit = VisitSession(subject_id=make_subject(s).id, created_by=user.id)
        s.add(visit)
        s.flush()
        trial = Trial(session_id=visit.id, number=1, status="recording")
        s.add(trial)
        s.flush()
        return trial.id, bearer(make_token(s, user))


def _revision(api: Api, trial_id: int) -> int:
    with api.db() as s:
        return s.get_one(Trial, trial_id).label_revision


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
        before = count_rows(s, Label, LabelEdit, AuditEvent)
    clash = await api.client.post(url, json=body | {"mode": "walk"}, headers=headers)
    assert clash.status_code == 409
    assert "'c-1'" in clash.json()["detail"]
    with api.db() as s:
        assert count_rows(s, Label, LabelEdit, AuditEvent) == before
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
        edits = s.query(LabelEdit).filter_by(label_id=label_id).order_by(LabelEdit.id).all()
        actions = [
            a
            for (a,) in s.query(AuditEvent.action)
            .filter_by(entity_type="label")
            .order_by(AuditEvent.id)
        ]
    assert [e.before is None for e in edits] == [True, False, False]
    assert edits[1].before["mode"] == "sit"
    assert edits[1].after["mode"] == "stair_ascent"
    assert edits[2].after["deleted"] is True
    assert actions == ["label.created", "label.updated", "label.deleted"]
    missing = await api.client.patch(f"{API}/labels/99999", json={"t_s": 1.0}, headers=headers)
    assert missing.status_code == 404
