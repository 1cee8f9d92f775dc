"""Who proposed a threshold set does not sign it (issue 17), on SQLite and PostgreSQL.

Before, the clinician who proposed a set (or started the tuning job that proposed it) could
approve it themselves. The default now refuses that with 403 before the password is looked
at (so it is no password oracle either), audits the attempt, and leaves the set proposed; a
second clinician signs it. ``EXOTUNE_ALLOW_SELF_APPROVAL=true`` allows it (a lab with one
clinician). The other tests run with it allowed (tests/conftest.py), so here it is set off.
"""

from __future__ import annotations

from typing import Any

import httpx
import pytest
from sqlalchemy import select

from exotune.core.types import ThresholdSet
from exotune.server.db.models import (
    AuditEventRow,
    LoginFailureRow,
    ThresholdSetRow,
    TuningJobRow,
    UserRow,
)
from exotune.server.services.set_verdicts import UNPROVEN
from exotune.server.services.threshold_sets import add_proposed
from exotune.server.settings import Settings

from .factories import PASSWORD, make_subject, make_token, make_user
from .helpers import API, Api, acknowledging, bearer, serving

pytestmark = pytest.mark.anyio


def test_the_default_refuses_self_approval() -> None:
    assert Settings.model_fields["allow_self_approval"].default is False


async def _sign(
    api: Api, headers: dict[str, str], row: dict[str, Any], password: str = PASSWORD
) -> httpx.Response:
    return await api.client.post(
        f"{API}/threshold-sets/{row['id']}/approve",
        json={"password": password, "meaning": "approved for use"} | acknowledging(row),
        headers=headers | {"If-Match": f'"{row["version"]}"'},
    )


async def _clinician(api: Api) -> tuple[int, dict[str, str]]:
    with api.db() as s:
        user = make_user(s, role="clinician")
        return user.id, bearer(make_token(s, user))


def _refusals(api: Api, set_id: int) -> list[Any]:
    with api.db() as s:
        return list(
            s.scalars(
                select(AuditEventRow.after).where(
                    AuditEventRow.action == "threshold_set.approval_refused",
                    AuditEventRow.entity_id == str(set_id),
                )
            )
        )


async def test_the_proposer_of_a_manual_set_cannot_sign_it(settings: Settings) -> None:
    async with serving(settings.model_copy(update={"allow_self_approval": False})) as api:
        _author_id, author = await _clinician(api)
        _other_id, other = await _clinician(api)
        with api.db() as s:
            subject_id = make_subject(s).id
        made = await api.client.post(
            f"{API}/subjects/{subject_id}/threshold-sets",
            json={"thresholds": {"W-SD": 9.0}},
            headers=author,
        )
        assert made.status_code == 201, made.text
        row = made.json()
        for password in (PASSWORD, "not the password"):  # refused before the password counts
            refused = await _sign(api, author, row, password)
            assert refused.status_code == 403, refused.text
            assert refused.json()["detail"] == (
                f"You proposed it: threshold set {row['id']} must be approved by another "
                "clinician. (A lab with one clinician can allow self-approval: "
                "EXOTUNE_ALLOW_SELF_APPROVAL=true.)"
            )
        assert _refusals(api, row["id"]) == [{"reason": "the signer proposed it"}] * 2
        with api.db() as s:
            assert s.get_one(ThresholdSetRow, row["id"]).status == "proposed"
            assert s.scalars(select(LoginFailureRow)).first() is None  # no password was tried

        signed = await _sign(api, other, row)
        assert signed.status_code == 200, signed.text
        assert signed.json()["status"] == "approved"


async def test_who_started_the_tuning_job_cannot_sign_its_result(settings: Settings) -> None:
    async with serving(settings.model_copy(update={"allow_self_approval": False})) as api:
        starter_id, starter = await _clinician(api)
        _other_id, other = await _clinician(api)
        with api.db() as s:
            subject = make_subject(s)
            job = TuningJobRow(
                subject_id=subject.id,
                method="sba",
                pair="W-SD",
                status="succeeded",
                created_by=starter_id,
            )
            s.add(job)
            s.flush()
            document = ThresholdSet.default(subject.exo_model).to_dict()
            document["thresholds"]["W-SD"] = 9.0
            thresholds = ThresholdSet.from_dict(document)
            proposed = add_proposed(
                s,
                subject=subject,
                thresholds=thresholds,
                source_method="sba",
                actor="system",
                tuning_job_id=job.id,
            )
            set_id, subject_id = proposed.id, subject.id
        listed = await api.client.get(
            f"{API}/subjects/{subject_id}/threshold-sets", headers=starter
        )
        (row,) = [x for x in listed.json() if x["id"] == set_id]
        refused = await _sign(api, starter, row)
        assert refused.status_code == 403, refused.text
        assert "You started the tuning job that proposed it" in refused.json()["detail"]
        assert _refusals(api, set_id) == [
            {"reason": "the signer started the tuning job that proposed it"}
        ]
        signed = await api.client.post(  # judged here at approval: unproven, acknowledged
            f"{API}/threshold-sets/{set_id}/approve",
            json={
                "password": PASSWORD,
                "meaning": "approved for use",
                "approve_despite": [UNPROVEN],
            },
            headers=other | {"If-Match": f'"{row["version"]}"'},
        )
        assert signed.status_code == 200, signed.text


async def test_the_setting_allows_a_single_clinician_lab(settings: Settings) -> None:
    async with serving(settings.model_copy(update={"allow_self_approval": True})) as api:
        _author_id, author = await _clinician(api)
        with api.db() as s:
            subject_id = make_subject(s).id
        made = await api.client.post(
            f"{API}/subjects/{subject_id}/threshold-sets",
            json={"thresholds": {"W-SD": 9.0}},
            headers=author,
        )
        signed = await _sign(api, author, made.json())
        assert signed.status_code == 200, signed.text


async def test_the_source_author_of_an_imported_set_cannot_sign_it_here(
    settings: Settings,
) -> None:
    """Review finding M4: exported, imported by an admin, then signed by its own author."""
    async with serving(settings.model_copy(update={"allow_self_approval": False})) as api:
        author_id, author = await _clinician(api)
        importer_id, _importer = await _clinician(api)
        _other_id, other = await _clinician(api)
        with api.db() as s:
            subject = make_subject(s)
            email = s.get_one(UserRow, author_id).email
            document = ThresholdSet.default(subject.exo_model).to_dict()
            document["thresholds"]["W-SD"] = 9.0
            proposed = add_proposed(
                s,
                subject=subject,
                thresholds=ThresholdSet.from_dict(document),
                source_method="manual",
                actor="importer",
                created_by=importer_id,
                metrics={"imported": {"status": "proposed", "created_by": email.upper()}},
            )
            set_id, version = proposed.id, proposed.version
        body = {"password": PASSWORD, "meaning": "approved for use", "approve_despite": [UNPROVEN]}
        url = f"{API}/threshold-sets/{set_id}/approve"
        match = {"If-Match": f'"{version}"'}
        refused = await api.client.post(url, json=body, headers=author | match)
        assert refused.status_code == 403, refused.text
        assert "You proposed it where it was exported from" in refused.json()["detail"]
        signed = await api.client.post(url, json=body, headers=other | match)
        assert signed.status_code == 200, signed.text
