"""One accuracy everywhere (issue 20): the same set over the same trials gives the same accuracy,
false-switch count and wrong-mode seconds in the subject summary, the report's data and the
per-trial evaluation endpoint; and the subjects list's "last trial" and accuracy follow a new
trial."""

from __future__ import annotations

from typing import Any

import pytest

from exotune.server.db.models import SubjectRow
from exotune.server.report import data as report_data

from .factories import PASSWORD, make_subject, make_token, make_user
from .helpers import API, Api, acknowledging, bearer
from .trialdata import trial_csv

pytestmark = pytest.mark.anyio
CODE = "ACC-020"
#: A stair-descent threshold low enough that some walking heel strikes reach it: false switches.
LOW_W_SD = 5.0


async def _import(api: Api, visit_id: int, headers: dict[str, str], k: int) -> int:
    upload = {"file": (f"t{k}.csv", trial_csv(CODE).encode())}
    done = await api.client.post(
        f"{API}/sessions/{visit_id}/trials/import", files=upload, headers=headers
    )
    assert done.status_code == 201, done.text
    return int(done.json()["trials"][0]["id"])


async def _evaluated(
    api: Api, trial_ids: list[int], set_id: int | None, headers: dict[str, str]
) -> dict[str, Any]:
    """The evaluation endpoint's per-trial figures, summed as the summary pools them."""
    out = {"detected": 0, "labelled": 0, "false_switches": 0, "wrong_mode_s": 0.0}
    query = {} if set_id is None else {"threshold_set_id": set_id}
    for trial_id in trial_ids:
        got = await api.client.get(
            f"{API}/trials/{trial_id}/evaluation", params=query, headers=headers
        )
        assert got.status_code == 200, got.text
        report = got.json()
        out["detected"] += report["overall"]["correct"]
        out["labelled"] += report["overall"]["total"]
        out["false_switches"] += report["false_switches"]["count"]
        out["wrong_mode_s"] += report["wrong_mode"]["s"]
    return out


def _from_summary(accuracy: dict[str, Any]) -> dict[str, Any]:
    return {k: accuracy[k] for k in ("detected", "labelled", "false_switches", "wrong_mode_s")}


def _from_report(column: dict[str, Any]) -> dict[str, Any]:
    overall, felt = column["counts"]["overall"], column["felt"]
    return {
        "detected": overall["correct"],
        "labelled": overall["total"],
        "false_switches": felt["false_switches"],
        "wrong_mode_s": felt["wrong_mode_s"],
    }


async def test_one_accuracy_in_the_summary_the_report_and_the_evaluation(api: Api) -> None:
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    visit_id = visit.json()["id"]
    trial_ids = [await _import(api, visit_id, headers, k) for k in range(2)]
    url = f"{API}/subjects/{subject_id}"

    # Nothing approved: what the device runs is the Table I defaults.
    summary = (await api.client.get(url, params={"accuracy": True}, headers=headers)).json()
    table_i = summary["accuracy"]
    assert (table_i["set"], table_i["version"], table_i["trials"]) == ("table_i", None, 2)
    assert _from_summary(table_i) == pytest.approx(await _evaluated(api, trial_ids, None, headers))

    # An approved set that switches falsely: the three places agree on it too.
    made = await api.client.post(
        f"{url}/threshold-sets", json={"thresholds": {"W-SD": LOW_W_SD}}, headers=headers
    )
    assert made.status_code == 201, made.text
    proposed = made.json()
    approved = await api.client.post(
        f"{API}/threshold-sets/{proposed['id']}/approve",
        json={"password": PASSWORD, "meaning": "approved for a supervised trial"}
        | acknowledging(proposed),
        headers=headers | {"If-Match": made.headers["ETag"]},
    )
    assert approved.status_code == 200, approved.text
    summary = (await api.client.get(url, params={"accuracy": True}, headers=headers)).json()
    mine = summary["accuracy"]
    assert (mine["set"], mine["version"], mine["trials"]) == ("approved", proposed["version"], 2)
    evaluated = await _evaluated(api, trial_ids, proposed["id"], headers)
    assert evaluated["false_switches"] > 0  # felt, and shown
    assert evaluated["wrong_mode_s"] > 0
    assert _from_summary(mine) == pytest.approx(evaluated)
    assert mine["accuracy"] == pytest.approx(100.0 * evaluated["detected"] / evaluated["labelled"])

    with api.db() as s:
        subject = s.get_one(SubjectRow, subject_id)
        columns = report_data.accuracy(s, subject=subject, trial_ids=trial_ids)["columns"]
    by_title = {c["title"]: c for c in columns}
    assert set(by_title) == {"Table I defaults", f"approved set v{proposed['version']}"}
    assert _from_report(by_title["Table I defaults"]) == pytest.approx(_from_summary(table_i))
    assert _from_report(by_title[f"approved set v{proposed['version']}"]) == pytest.approx(
        _from_summary(mine)
    )
    # The report's HTML prints the same figures as the summary.
    html = (await api.client.get(f"{url}/report.html", headers=headers)).text
    assert f"{mine['accuracy']:.1f} % ({mine['detected']}/{mine['labelled']})" in html
    assert f"{mine['wrong_mode_s']:.1f} s" in html


async def test_a_new_trial_moves_the_last_trial_and_the_accuracy(api: Api) -> None:
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    visit_id = visit.json()["id"]
    await _import(api, visit_id, headers, 0)

    async def listed() -> dict[str, Any]:
        got = await api.client.get(
            f"{API}/subjects", params={"q": CODE, "accuracy": True}, headers=headers
        )
        assert got.status_code == 200, got.text
        (row,) = got.json()
        return dict(row)

    before = await listed()
    assert before["accuracy"]["trials"] == 1
    newest = await _import(api, visit_id, headers, 1)  # a new trial in the same (open) session
    after = await listed()
    trials = await api.client.get(f"{API}/subjects/{subject_id}/trials", headers=headers)
    started = {t["id"]: t["started_at"] for t in trials.json()}
    assert after["last_trial_at"] == started[newest]
    assert after["last_trial_at"] > before["last_trial_at"]
    assert after["last_session_at"] == before["last_session_at"]  # the session started once
    assert (after["trial_count"], after["accuracy"]["trials"]) == (2, 2)
    assert after["accuracy"]["labelled"] == 2 * before["accuracy"]["labelled"]
