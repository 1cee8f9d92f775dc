"""The path from proposal to signature honours the verdict on unseen trials (issue 16).

A job whose result changes no threshold proposes no set. A set its job did not offer
(worse, or no better, on trials it did not train on) is approved only by a request that
names exactly what it is approved despite; that goes into the signature's meaning and the
audit entry. An offered set approves as before; a manual one is judged too
(tests/api/test_set_verdicts.py).
"""

from __future__ import annotations

from functools import cache
from typing import Any

import pytest
from sqlalchemy import select

from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial
from exotune.server.db.models import (
    AuditEventRow,
    LoginFailureRow,
    SubjectRow,
    ThresholdSetRow,
    TuningJobRow,
    UserRow,
)
from exotune.server.services import audit

from .factories import PASSWORD, count_rows, make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .test_tuning_flow import _subject_with_trials, _wait
from .trialdata import for_subject

pytestmark = pytest.mark.anyio
CODE = "SIM-101"
MEANING = "approved for use"
#: What a refused approval must leave as it was (beside its one audit entry).
TABLES = (AuditEventRow, ThresholdSetRow, SubjectRow, TuningJobRow, LoginFailureRow)


@cache
def mixed_trials() -> tuple[list[Trial], list[Trial]]:
    """Two trials of a misaligned outlier (to train on) and three of a typical subject.

    SBA scales W-SD/SD-W to the misaligned subject's ICF-2 (its margin step keeps them clear
    of that subject's own values); on the typical subject's trials (the evaluation trials)
    those thresholds lose a W-SD detection and add false switches into stair descent and time
    in a wrong mode: a proposal the verdict does not offer. (Before SBA's margin step, the
    third outlier of seed 1 and the first typical subject of seed 5 made this case; with it,
    SBA's proposal from them changes nothing there.)
    """
    outliers = simulate_cohort(7, seed=1, exo_model="ewalk", profile="outlier", n_trials=3)
    assert outliers[6][0].outlier_kind == "misaligned"
    typical = simulate_cohort(3, seed=6, exo_model="ewalk", profile="typical", n_trials=3)
    return [t.trial for t in outliers[6][1][:2]], [t.trial for t in typical[2][1]]


async def _import(
    api: Api, headers: dict[str, str], subject_id: int, trials: list[Trial]
) -> list[int]:
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    ids = []
    for k, trial in enumerate(trials):
        response = await api.client.post(
            f"{API}/sessions/{visit.json()['id']}/trials/import",
            files={"file": (f"t{k}.csv", format_trial(for_subject(trial, CODE)).encode())},
            headers=headers,
        )
        assert response.status_code == 201, response.text
        ids.append(response.json()["trials"][0]["id"])
    return ids


async def _approve(
    api: Api,
    set_id: int,
    headers: dict[str, str],
    *,
    despite: list[str] | None = None,
    password: str = PASSWORD,
    meaning: str = MEANING,
) -> Any:
    listed = f"{API}/subjects/{_subject_of(api, set_id)}/threshold-sets"
    etag = (await api.client.get(listed, headers=headers)).headers["ETag"]
    body: dict[str, Any] = {"password": password, "meaning": meaning}
    if despite is not None:
        body["approve_despite"] = despite
    return await api.client.post(
        f"{API}/threshold-sets/{set_id}/approve", json=body, headers=headers | {"If-Match": etag}
    )


def _subject_of(api: Api, set_id: int) -> int:
    with api.db() as s:
        return s.get_one(ThresholdSetRow, set_id).subject_id


def _actions(api: Api, set_id: int) -> list[tuple[str, dict[str, Any] | None]]:
    with api.db() as s:
        rows = s.scalars(
            select(AuditEventRow)
            .where(
                AuditEventRow.entity_type == "threshold_set",
                AuditEventRow.entity_id == str(set_id),
            )
            .order_by(AuditEventRow.id)
        )
        return [(row.action, row.after) for row in rows]


async def _not_offered_set(api: Api) -> tuple[dict[str, str], dict[str, Any], dict[str, Any]]:
    """Clinician headers, the job (succeeded) and the set it proposed but did not offer."""
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
    train, evaluation = mixed_trials()
    train_ids = await _import(api, clinician, subject_id, train)
    eval_ids = await _import(api, clinician, subject_id, evaluation)
    started = await api.client.post(
        f"{API}/subjects/{subject_id}/tuning-jobs",
        json={
            "method": "sba",
            "pair": "W-SD",
            "train_trial_ids": train_ids,
            "eval_trial_ids": eval_ids,
        },
        headers=clinician,
    )
    assert started.status_code == 202, started.text
    job = await _wait(api, started.json()["id"], clinician)
    assert job["status"] == "succeeded", job
    listed = await api.client.get(f"{API}/subjects/{subject_id}/threshold-sets", headers=clinician)
    (proposed,) = listed.json()
    return clinician, job, proposed


async def _sba_w_sd(api: Api, subject_id: int, headers: dict[str, str]) -> dict[str, Any]:
    started = await api.client.post(
        f"{API}/subjects/{subject_id}/tuning-jobs",
        json={"method": "sba", "pair": "W-SD"},
        headers=headers,
    )
    assert started.status_code == 202, started.text
    job = await _wait(api, started.json()["id"], headers)
    assert job["status"] == "succeeded", job
    return job


async def test_a_job_that_changes_no_threshold_proposes_no_set(api: Api) -> None:
    clinician, subject_id, _ = await _subject_with_trials(api)
    # SBA on the small-step-descent outlier, twice: the first job's W-SD/SD-W is offered and
    # approved; the second, on the same trials, proposes exactly the thresholds in use.
    first = await _sba_w_sd(api, subject_id, clinician)
    assert first["result"]["proof"]["offered"] is True, first["result"]["proof"]
    (offered,) = (
        await api.client.get(f"{API}/subjects/{subject_id}/threshold-sets", headers=clinician)
    ).json()
    assert (await _approve(api, offered["id"], clinician)).status_code == 200
    job = await _sba_w_sd(api, subject_id, clinician)
    proof = job["result"]["proof"]
    assert (proof["changed"], proof["offered"]) == (False, False)
    assert job["result"]["threshold_set"] == {
        "proposed": False,
        "message": "No threshold set proposed: it changes no threshold.",
    }
    listed = await api.client.get(f"{API}/subjects/{subject_id}/threshold-sets", headers=clinician)
    assert [(row["id"], row["status"]) for row in listed.json()] == [(offered["id"], "approved")]
    subject = await api.client.get(f"{API}/subjects/{subject_id}", headers=clinician)
    assert subject.json()["proposed_count"] == 0
    with api.db() as s:
        actions = list(s.scalars(select(AuditEventRow.action)))
    assert actions.count("tuning_job.succeeded") == 2
    assert actions.count("threshold_set.proposed") == 1  # the first job's, none for the second
    report = await api.client.get(f"{API}/subjects/{subject_id}/report.html", headers=clinician)
    assert "No threshold set proposed: it changes no threshold." in report.text


async def test_a_set_not_offered_records_why_and_what_the_user_would_feel(api: Api) -> None:
    clinician, job, proposed = await _not_offered_set(api)
    proof = job["result"]["proof"]
    assert proof["basis"] == "evaluation trials"
    assert (proof["changed"], proof["offered"]) == (True, False)
    regressions = proof["regressions"]
    assert any("W-SD detection" in r for r in regressions), regressions
    assert any("false switch" in r for r in regressions), regressions
    assert job["result"]["threshold_set"] == {
        "proposed": True,
        "id": proposed["id"],
        "version": 1,
        "offered": False,
    }
    metrics = proposed["metrics"]
    deltas = proof["deltas"]
    assert {k: metrics[k] for k in ("offered", "reason", "regressions", "approve_despite")} == {
        "offered": False,
        "reason": proof["reason"],
        "regressions": regressions,
        "approve_despite": regressions,
    }
    assert (metrics["proof_basis"], metrics["proof_trials"]) == (proof["basis"], proof["trials"])
    assert (metrics["before_false_switches"], metrics["after_false_switches"]) == (
        deltas["false_switches"]["before"],
        deltas["false_switches"]["after"],
    )
    assert (
        metrics["before_false_switches_per_min"],
        metrics["after_false_switches_per_min"],
    ) == (deltas["false_switches"]["per_min_before"], deltas["false_switches"]["per_min_after"])
    assert metrics["after_false_switches_per_min"] > metrics["before_false_switches_per_min"]
    assert (metrics["before_wrong_mode_s"], metrics["after_wrong_mode_s"]) == (
        deltas["wrong_mode_s"]["before"],
        deltas["wrong_mode_s"]["after"],
    )
    assert metrics["before_overall_accuracy"] == job["result"]["before"]["overall"]["accuracy"]
    report = await api.client.get(
        f"{API}/subjects/{proposed['subject_id']}/report.html", headers=clinician
    )
    assert "v1 (proposed, not offered: worse or no better on unseen trials)" in report.text


async def test_a_set_not_offered_is_approved_only_despite_each_regression(api: Api) -> None:
    clinician, job, proposed = await _not_offered_set(api)
    set_id = proposed["id"]
    regressions = proposed["metrics"]["regressions"]
    assert len(regressions) >= 2
    why = proposed["metrics"]["reason"].removeprefix("Not offered: ")
    confirm = "To approve it anyway, confirm each regression: " + "; ".join(regressions) + "."

    refused = await _approve(api, set_id, clinician)
    assert refused.status_code == 409, refused.text
    assert refused.json()["detail"] == f"This set is not offered for approval: {why} {confirm}"

    for stale in (regressions[:-1], [*regressions, "adds 1 false switch(es)"], ["all fine"]):
        partial = await _approve(api, set_id, clinician, despite=stale)
        assert partial.status_code == 409, (stale, partial.text)
        assert partial.json()["detail"] == (
            "The acknowledgement does not name this set's regressions exactly. "
            f"This set is not offered for approval: {why} {confirm}"
        )
    # The password is checked first, as for every approval.
    wrong = await _approve(api, set_id, clinician, despite=regressions, password="not it")
    assert wrong.status_code == 403, wrong.text
    # Each refusal is audited (issue 16: the four 409s above were not).
    assert [a for a, _ in _actions(api, set_id)] == [
        "threshold_set.proposed",
        *["threshold_set.approval_refused"] * 5,
    ]

    # The signature's meaning is one of a list (issue 17; it was free text up to 255
    # characters); what it is despite comes after it.
    free = await _approve(
        api, set_id, clinician, despite=regressions, meaning="approved after a chat"
    )
    assert free.status_code == 422, free.text
    assert "approved for a supervised trial" in free.json()["detail"]
    meaning = "approved for a supervised trial"
    approved = await _approve(
        api, set_id, clinician, despite=list(reversed(regressions)), meaning=meaning
    )
    assert approved.status_code == 200, approved.text
    signed = f"{meaning}; approved despite: " + "; ".join(regressions)
    assert (approved.json()["status"], approved.json()["meaning"]) == ("approved", signed)
    action, after = _actions(api, set_id)[-1]
    assert action == "threshold_set.approved"
    assert after is not None
    assert (after["despite"], after["decision_meaning"]) == (regressions, signed)


async def test_a_refused_acknowledgement_is_audited_and_writes_nothing_else(api: Api) -> None:
    """A 409 for a set not offered keeps one attempt entry: who, which set, what was missing."""
    clinician, _job, proposed = await _not_offered_set(api)
    set_id = proposed["id"]
    regressions = proposed["metrics"]["regressions"]
    with api.db() as s:
        email = s.scalar(select(UserRow.email).where(UserRow.role == "clinician"))
        before = count_rows(s, *TABLES)
    attempts: list[tuple[list[str] | None, list[str], list[str]]] = [
        (None, regressions, []),
        (regressions[:1], regressions[1:], []),
        ([*regressions, "all fine"], [], ["all fine"]),
    ]
    for given, missing, extra in attempts:
        refused = await _approve(api, set_id, clinician, despite=given)
        assert refused.status_code == 409, refused.text
        with api.db() as s:
            entry = s.scalars(select(AuditEventRow).order_by(AuditEventRow.id.desc())).first()
            assert entry is not None
            assert (entry.action, entry.entity_type, entry.entity_id) == (
                "threshold_set.approval_refused",
                "threshold_set",
                str(set_id),
            )
            assert entry.actor == email
            assert entry.after == {
                "reason": "not offered and not acknowledged",
                "not_acknowledged": missing,
                "not_required": extra,
            }
    with api.db() as s:
        after = count_rows(s, *TABLES)
        row = s.get_one(ThresholdSetRow, set_id)
        assert (row.status, row.decided_by, row.decision_meaning) == ("proposed", None, None)
        assert audit.verify_chain(s).ok
    assert after == before | {"audit_events": before["audit_events"] + len(attempts)}


async def test_an_offered_set_approves_as_before_and_a_manual_one_is_judged(api: Api) -> None:
    clinician, subject_id, _ = await _subject_with_trials(api)
    started = await api.client.post(
        f"{API}/subjects/{subject_id}/tuning-jobs",
        json={"method": "gsa", "pair": "W-SD"},
        headers=clinician,
    )
    assert started.status_code == 202, started.text
    job = await _wait(api, started.json()["id"], clinician)
    assert job["status"] == "succeeded", job
    assert job["result"]["proof"]["offered"] is True, job["result"]["proof"]
    listed = await api.client.get(f"{API}/subjects/{subject_id}/threshold-sets", headers=clinician)
    (offered,) = listed.json()
    metrics = offered["metrics"]
    assert (metrics["offered"], metrics["regressions"], metrics["approve_despite"]) == (
        True,
        [],
        [],
    )
    assert metrics["reason"].startswith("Offered: ")
    assert metrics["after_wrong_mode_s"] < metrics["before_wrong_mode_s"]

    needless = await _approve(api, offered["id"], clinician, despite=["adds 1 false switch(es)"])
    assert needless.status_code == 409, needless.text
    assert needless.json()["detail"] == (
        f"Threshold set {offered['id']} is not one to approve despite anything: its tuning job "
        "offered it as it is. Approve it without approve_despite."
    )
    approved = await _approve(api, offered["id"], clinician, despite=[])
    assert approved.status_code == 200, approved.text
    assert approved.json()["meaning"] == MEANING
    action, after = _actions(api, offered["id"])[-1]
    assert (action, after and after["despite"]) == ("threshold_set.approved", [])

    manual = await api.client.post(
        f"{API}/subjects/{subject_id}/threshold-sets",
        json={"thresholds": {"W-SD": 9.0}},
        headers=clinician,
    )
    assert manual.status_code == 201, manual.text
    # A manual set is judged too (issue 16; tests/api/test_set_verdicts.py), against the
    # approved set, on every labelled trial: no longer approved as before.
    metrics = manual.json()["metrics"]
    assert metrics["judged"] == {
        "at": "proposal",
        "against": {"threshold_set_id": offered["id"], "version": offered["version"]},
    }
    assert metrics["offered"] is False
    refused = await _approve(api, manual.json()["id"], clinician, despite=["anything"])
    assert refused.status_code == 409
    assert "The acknowledgement does not name this set's regressions" in refused.json()["detail"]
    done = await _approve(api, manual.json()["id"], clinician, despite=metrics["approve_despite"])
    assert done.status_code == 200, done.text
    assert done.json()["meaning"] == (
        f"{MEANING}; approved despite: " + "; ".join(metrics["approve_despite"])
    )


async def test_a_set_no_better_on_unseen_trials_is_approved_only_despite_the_reason(
    api: Api,
) -> None:
    """Not offered without a regression (it changes nothing there): the reason is confirmed."""
    clinician, subject_id, _ = await _subject_with_trials(api)
    # SBA of the sit pair on the small-step-descent outlier: W-S/S-W move, nothing changes.
    started = await api.client.post(
        f"{API}/subjects/{subject_id}/tuning-jobs",
        json={"method": "sba", "pair": "W-S"},
        headers=clinician,
    )
    assert started.status_code == 202, started.text
    job = await _wait(api, started.json()["id"], clinician)
    proof = job["result"]["proof"]
    assert (proof["changed"], proof["offered"], proof["regressions"]) == (True, False, [])
    (proposed,) = (
        await api.client.get(f"{API}/subjects/{subject_id}/threshold-sets", headers=clinician)
    ).json()
    phrase = proof["reason"].removeprefix("Not offered: ").rstrip(".")
    assert phrase.endswith("it changes nothing"), phrase
    assert proposed["metrics"]["approve_despite"] == [phrase]

    refused = await _approve(api, proposed["id"], clinician, despite=[])
    assert refused.status_code == 409, refused.text
    assert refused.json()["detail"] == (
        f"This set is not offered for approval: {phrase}. To approve it anyway, confirm that "
        f"you approve it despite: {phrase}."
    )
    approved = await _approve(api, proposed["id"], clinician, despite=[phrase])
    assert approved.status_code == 200, approved.text
    assert approved.json()["meaning"] == f"{MEANING}; approved despite: {phrase}"
