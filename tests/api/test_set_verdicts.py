"""Sets no tuning job judged go through the same gate as job sets (issue 16).

A manual set is judged when it is proposed; a set without a verdict of this server's (an
older job's, an imported one, whatever verdict its zip claims) when it is approved: against
the subject's approved set (else Table I), on every labelled trial of the subject, with the
core judge the jobs use. A set with regressions needs ``approve_despite`` naming each; a set
that cannot be judged (no labelled trial) needs the named acknowledgement ``UNPROVEN``.
"""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy import select

from exotune.core.types import ThresholdSet
from exotune.server.db.models import AuditEventRow, ThresholdSetRow
from exotune.server.services.set_verdicts import UNPROVEN

from .factories import PASSWORD, make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .test_tuning_flow import _subject_with_trials

pytestmark = pytest.mark.anyio
MEANING = "approved for use"
#: W-S far above the outlier's sit-down speeds: every sit-down is missed.
MISSES_SITTING = {"W-S": 60.0}


async def _approve(
    api: Api, set_id: int, headers: dict[str, str], despite: list[str] | None = None
) -> Any:
    with api.db() as s:
        subject_id = s.get_one(ThresholdSetRow, set_id).subject_id
    listed = f"{API}/subjects/{subject_id}/threshold-sets"
    etag = (await api.client.get(listed, headers=headers)).headers["ETag"]
    body: dict[str, Any] = {"password": PASSWORD, "meaning": MEANING}
    if despite is not None:
        body["approve_despite"] = despite
    return await api.client.post(
        f"{API}/threshold-sets/{set_id}/approve", json=body, headers=headers | {"If-Match": etag}
    )


async def _propose(
    api: Api, subject_id: int, headers: dict[str, str], thresholds: dict[str, float]
) -> dict[str, Any]:
    response = await api.client.post(
        f"{API}/subjects/{subject_id}/threshold-sets",
        json={"thresholds": thresholds},
        headers=headers,
    )
    assert response.status_code == 201, response.text
    return dict(response.json())


def _actions(api: Api, set_id: int) -> list[str]:
    with api.db() as s:
        return list(
            s.scalars(
                select(AuditEventRow.action)
                .where(AuditEventRow.entity_id == str(set_id))
                .where(AuditEventRow.entity_type == "threshold_set")
                .order_by(AuditEventRow.id)
            )
        )


async def test_a_manual_set_is_judged_at_proposal_and_approved_only_despite_it(
    api: Api,
) -> None:
    clinician, subject_id, trial_ids = await _subject_with_trials(api)
    proposed = await _propose(api, subject_id, clinician, MISSES_SITTING)
    metrics = proposed["metrics"]
    assert metrics["judged"] == {"at": "proposal", "against": {"table_i": "ewalk"}}
    assert metrics["proof_basis"] == "labelled trials"
    assert metrics["proof_trials"] == [f"trial {i}" for i in trial_ids]
    assert metrics["offered"] is False
    assert metrics["reason"].startswith("Not offered: on the subject's labelled trials it loses")
    assert any("W-S detection" in r for r in metrics["regressions"]), metrics
    assert metrics["approve_despite"] == metrics["regressions"]
    assert metrics["after_overall_accuracy"] < metrics["before_overall_accuracy"]

    refused = await _approve(api, proposed["id"], clinician)
    assert refused.status_code == 409, refused.text
    assert "To approve it anyway, confirm each regression: " in refused.json()["detail"]
    approved = await _approve(api, proposed["id"], clinician, metrics["regressions"])
    assert approved.status_code == 200, approved.text
    assert approved.json()["meaning"] == (
        f"{MEANING}; approved despite: " + "; ".join(metrics["regressions"])
    )
    assert _actions(api, proposed["id"]) == [
        "threshold_set.proposed",
        "threshold_set.approval_refused",
        "threshold_set.approved",
    ]


async def test_a_manual_set_that_helps_is_offered(api: Api) -> None:
    """The small-step descender: the defaults miss W-SD; a lower W-SD detects it."""
    clinician, subject_id, _ = await _subject_with_trials(api)
    proposed = await _propose(api, subject_id, clinician, {"W-SD": 5.0, "SD-W": 4.5})
    metrics = proposed["metrics"]
    assert (metrics["offered"], metrics["approve_despite"]) == (True, []), metrics
    assert metrics["reason"].startswith("Offered: on the subject's labelled trials it detects")
    needless = await _approve(api, proposed["id"], clinician, ["anything"])
    assert needless.status_code == 409
    done = await _approve(api, proposed["id"], clinician)
    assert done.status_code == 200, done.text
    assert done.json()["meaning"] == MEANING


async def test_a_set_without_labelled_trials_is_approved_only_as_unproven(api: Api) -> None:
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code="SIM-201").id
    proposed = await _propose(api, subject_id, clinician, {"W-SD": 9.0})
    metrics = proposed["metrics"]
    assert (metrics["offered"], metrics["proof_basis"], metrics["proof_trials"]) == (
        False,
        "none",
        [],
    )
    assert metrics["approve_despite"] == [UNPROVEN]
    refused = await _approve(api, proposed["id"], clinician)
    assert refused.status_code == 409, refused.text
    assert refused.json()["detail"] == (
        f"This set is not offered for approval: {UNPROVEN}. To approve it anyway, confirm that "
        f"you approve it despite: {UNPROVEN}."
    )
    approved = await _approve(api, proposed["id"], clinician, [UNPROVEN])
    assert approved.status_code == 200, approved.text
    assert approved.json()["meaning"] == f"{MEANING}; approved despite: {UNPROVEN}"


async def test_a_set_without_a_verdict_is_judged_when_approved(api: Api) -> None:
    """An older job's set, and an imported one whose zip claims it was offered."""
    clinician, subject_id, _ = await _subject_with_trials(api)
    worse = ThresholdSet.default("ewalk").with_values({"W-S": 60.0}).to_dict()
    with api.db() as s:
        old = ThresholdSetRow(
            subject_id=subject_id, version=1, status="proposed", document=worse,
            source_method="bo", metrics={"best_j": 1.0},
        )  # fmt: skip
        forged = ThresholdSetRow(
            subject_id=subject_id, version=2, status="proposed", document=worse,
            source_method="manual",
            metrics={"offered": True, "approve_despite": [], "judged": {"at": "proposal"},
                     "imported": {"status": "approved"}},
        )  # fmt: skip
        s.add_all([old, forged])
        s.flush()
        ids = (old.id, forged.id)
    for set_id in ids:
        refused = await _approve(api, set_id, clinician)
        assert refused.status_code == 409, refused.text
        assert "confirm each regression" in refused.json()["detail"]
        # The verdict is kept (the dialog shows what to confirm), with its audit entry.
        assert _actions(api, set_id) == [
            "threshold_set.judged",
            "threshold_set.approval_refused",
        ]
        listed = await api.client.get(
            f"{API}/subjects/{subject_id}/threshold-sets", headers=clinician
        )
        (view,) = [v for v in listed.json() if v["id"] == set_id]
        metrics = view["metrics"]
        assert (metrics["offered"], metrics["judged"]["at"]) == (False, "approval")
        assert any("W-S detection" in r for r in metrics["regressions"]), metrics
    # Judged once: the second attempt uses the stored verdict.
    approved = await _approve(api, ids[1], clinician, metrics["regressions"])
    assert approved.status_code == 200, approved.text
    assert _actions(api, ids[1])[-1] == "threshold_set.approved"
    assert _actions(api, ids[1]).count("threshold_set.judged") == 1
    with api.db() as s:
        assert s.get_one(ThresholdSetRow, ids[1]).metrics["imported"] == {"status": "approved"}


async def test_a_set_judged_against_an_older_approved_set_is_judged_again(api: Api) -> None:
    clinician, subject_id, _ = await _subject_with_trials(api)
    helps = await _propose(api, subject_id, clinician, {"W-SD": 5.0, "SD-W": 4.5})
    same = await _propose(api, subject_id, clinician, {"W-SD": 5.0, "SD-W": 4.55})
    assert same["metrics"]["offered"] is True  # against Table I, like the first
    assert (await _approve(api, helps["id"], clinician)).status_code == 200
    # Against the approved v1 the second set changes nothing on the trials: judged anew, not
    # offered (a set with v1's very values is refused outright: the test below).
    again = await _approve(api, same["id"], clinician)
    assert again.status_code == 409, again.text
    assert "it changes nothing" in again.json()["detail"]
    with api.db() as s:
        judged = s.get_one(ThresholdSetRow, same["id"]).metrics["judged"]
    assert judged == {
        "at": "approval",
        "against": {"threshold_set_id": helps["id"], "version": helps["version"]},
    }


async def test_a_set_that_changes_nothing_the_device_runs_is_not_approved(api: Api) -> None:
    """Issue 20 #4: a job that started before an approval can propose the values approved
    since ("0 of 6 thresholds changed"); the defaults when nothing is approved likewise."""
    clinician, subject_id, _ = await _subject_with_trials(api)
    helps = await _propose(api, subject_id, clinician, {"W-SD": 5.0, "SD-W": 4.5})
    assert (await _approve(api, helps["id"], clinician)).status_code == 200
    with api.db() as s:
        approved = s.get_one(ThresholdSetRow, helps["id"])
        same = ThresholdSetRow(
            subject_id=subject_id, version=approved.version + 1, status="proposed",
            document=dict(approved.document), source_method="bo",
            metrics={"offered": True, "approve_despite": [], "judged": {"at": "proposal"}},
        )  # fmt: skip
        s.add(same)
        s.flush()
        same_id, same_version = same.id, same.version
    refused = await _approve(api, same_id, clinician)
    assert refused.status_code == 409, refused.text
    assert refused.json()["detail"] == (
        f"Version {same_version} has the same thresholds as the approved version "
        f"{approved.version}: approving it would change nothing the device runs. "
        "Reject it, or leave it proposed."
    )
    with api.db() as s:
        assert s.get_one(ThresholdSetRow, same_id).status == "proposed"
        assert s.get_one(ThresholdSetRow, helps["id"]).status == "approved"

    with api.db() as s:
        other = make_subject(s, code="SIM-202")
        defaults = ThresholdSetRow(
            subject_id=other.id, version=1, status="proposed",
            document=ThresholdSet.default(other.exo_model).to_dict(), source_method="manual",
            metrics={"offered": False, "approve_despite": [UNPROVEN], "judged": {"at": "proposal"}},
        )  # fmt: skip
        s.add(defaults)
        s.flush()
        defaults_id = defaults.id
    refused = await _approve(api, defaults_id, clinician, [UNPROVEN])
    assert refused.status_code == 409, refused.text
    assert "has the Table I defaults the device runs" in refused.json()["detail"]

    # an exoskeleton without Table I defaults runs nothing until a set is approved: no 500
    with api.db() as s:
        other = make_subject(s, code="SIM-203", exo_model="other")
        first = ThresholdSetRow(
            subject_id=other.id, version=1, status="proposed",
            document=ThresholdSet.default("ewalk").to_dict(), source_method="manual",
            metrics={"offered": False, "approve_despite": [UNPROVEN], "judged": {"at": "proposal"}},
        )  # fmt: skip
        s.add(first)
        s.flush()
        first_id = first.id
    approved = await _approve(api, first_id, clinician, [UNPROVEN])
    assert approved.status_code == 200, approved.text
