"""``exotune subjects create|list|show`` answer what the API answers, on SQLite and PostgreSQL.

The commands call the services of ``/api/v1/subjects`` on the configured database; here
the CLI and the running app share one database, and every ``--json`` answer is compared
with the API's own answer for the same thing.
"""

from __future__ import annotations

import json
from typing import Any

import pytest
from sqlalchemy import select
from typer.testing import CliRunner

from exotune.cli import app
from exotune.server.db.models import AuditEventRow
from exotune.server.settings import Settings

from .factories import make_device, make_token, make_user
from .helpers import API, Api, bearer

pytestmark = pytest.mark.anyio


def cli(settings: Settings, *args: str) -> tuple[int, str, str]:
    env = {"EXOTUNE_DATA_DIR": str(settings.data_dir)}
    if settings.database_url:
        env["EXOTUNE_DATABASE_URL"] = settings.database_url
    result = CliRunner().invoke(app, list(args), env=env)
    return result.exit_code, result.stdout, result.stderr


def _created_entry(api: Api, subject_id: int) -> dict[str, Any]:
    """The subject's ``subject.created`` audit entry, without what differs per entry."""
    with api.db() as s:
        entry = s.scalars(
            select(AuditEventRow).where(
                AuditEventRow.action == "subject.created",
                AuditEventRow.entity_id == str(subject_id),
            )
        ).one()
        return {
            "actor": entry.actor,
            "entity_type": entry.entity_type,
            "before": entry.before,
            "after": {k: v for k, v in (entry.after or {}).items() if k != "code"},
        }


async def test_create_is_post_subjects_and_its_audit_entry(api: Api, settings: Settings) -> None:
    with api.db() as s:
        user = make_user(s, role="clinician", email="clin@clinic.example")
        headers, email = bearer(make_token(s, user)), user.email
    body = {"exo_model": "other", "height_cm": 171.5, "weight_kg": 72.6, "notes": "knee log"}
    posted = await api.client.post(
        f"{API}/subjects", json={"code": "P-API"} | body, headers=headers
    )
    assert posted.status_code == 201, posted.text
    code, out, err = cli(
        settings,
        "subjects", "create", "--code", "P-CLI", "--exo", "other", "--height-cm", "171.5",
        "--weight-kg", "72.6", "--notes", "knee log", "--as", "CLIN@clinic.example", "--json",
    )  # fmt: skip
    assert code == 0, err
    created = json.loads(out)
    shown = await api.client.get(f"{API}/subjects/{created['id']}", headers=headers)
    assert shown.json() == created
    api_answer = posted.json()
    assert {k: v for k, v in created.items() if k not in ("id", "code", "created_at")} == {
        k: v for k, v in api_answer.items() if k not in ("id", "code", "created_at")
    }
    assert _created_entry(api, created["id"]) == _created_entry(api, api_answer["id"])
    assert _created_entry(api, created["id"])["actor"] == email
    # The API's 409 for a code taken is the CLI's exit 2, nothing stored.
    code, out, err = cli(
        settings, "subjects", "create", "--code", "P-API", "--exo", "ewalk", "--as", email
    )
    assert (code, out) == (2, "")
    assert err.startswith("error: A subject with the code 'P-API' already exists.")
    listed = await api.client.get(f"{API}/subjects", headers=headers)
    assert [s["code"] for s in listed.json()] == ["P-API", "P-CLI"]


async def test_list_and_show_answer_what_the_api_answers(api: Api, settings: Settings) -> None:
    with api.db() as s:
        user = make_user(s, role="clinician", email="clin@clinic.example")
        headers = bearer(make_token(s, user))
        make_device(s, serial="EW-CLI-7")
    ids = {}
    for subject_code in ("S-02", "S-01", "X-01"):
        made = await api.client.post(
            f"{API}/subjects", json={"code": subject_code, "exo_model": "ewalk"}, headers=headers
        )
        ids[subject_code] = made.json()["id"]
    subject_id = ids["S-02"]
    devices = (await api.client.get(f"{API}/devices", headers=headers)).json()
    for body in (
        {"subject_id": subject_id},
        {"subject_id": subject_id, "device_id": devices[0]["id"]},
    ):
        made = await api.client.post(f"{API}/sessions", json=body, headers=headers)
        assert made.status_code == 201, made.text
    for w_sd in (9.0, 8.0):
        made = await api.client.post(
            f"{API}/subjects/{subject_id}/threshold-sets",
            json={"thresholds": {"W-SD": w_sd}},
            headers=headers,
        )
        assert made.status_code == 201, made.text

    code, out, err = cli(settings, "subjects", "show", "S-02", "--json")
    assert code == 0, err
    shown = json.loads(out)
    subject = await api.client.get(f"{API}/subjects/{subject_id}", headers=headers)
    visits = await api.client.get(f"{API}/sessions?subject_id={subject_id}", headers=headers)
    sets = await api.client.get(f"{API}/subjects/{subject_id}/threshold-sets", headers=headers)
    assert shown == {
        "subject": subject.json(),
        "sessions": visits.json(),
        "threshold_sets": sets.json(),
    }
    assert shown["subject"]["proposed_count"] == 2
    assert [t["version"] for t in shown["threshold_sets"]] == [2, 1]
    assert [v["device_serial"] for v in shown["sessions"]] == ["EW-CLI-7", None]

    code, out, err = cli(settings, "subjects", "list", "--q", "s-0", "--json")
    assert code == 0, err
    answer = await api.client.get(f"{API}/subjects?q=s-0", headers=headers)
    assert json.loads(out) == answer.json()
    assert [s["code"] for s in json.loads(out)] == ["S-01", "S-02"]
