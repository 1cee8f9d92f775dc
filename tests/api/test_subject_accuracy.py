"""One accuracy (issue 20 #5, docs/api.md "Accuracy"): what the device runs, over every labelled
trial of the subject, the same number in the subject view, the list and the report."""

from __future__ import annotations

from typing import Any

import pytest

from exotune.server.db.models import SubjectRow
from exotune.server.report.data import accuracy as report_accuracy

from .helpers import API, Api
from .test_set_verdicts import _approve, _propose
from .test_tuning_flow import _subject_with_trials

pytestmark = pytest.mark.anyio


async def _pooled(api: Api, headers: dict[str, str], trial_ids: list[int], set_id: int | None):
    correct = total = switches = 0
    wrong = 0.0
    for trial_id in trial_ids:
        query = {} if set_id is None else {"threshold_set_id": set_id}
        report = (
            await api.client.get(
                f"{API}/trials/{trial_id}/evaluation", params=query, headers=headers
            )
        ).json()
        correct += report["overall"]["correct"]
        total += report["overall"]["total"]
        switches += report["false_switches"]["count"]
        wrong += report["wrong_mode"]["s"]
    return correct, total, switches, wrong


async def test_the_subject_accuracy_is_what_the_device_runs_over_every_labelled_trial(
    api: Api,
) -> None:
    clinician, subject_id, trial_ids = await _subject_with_trials(api)

    async def shown() -> dict[str, Any]:
        one = await api.client.get(
            f"{API}/subjects/{subject_id}", params={"accuracy": "true"}, headers=clinician
        )
        assert one.status_code == 200, one.text
        bare = await api.client.get(f"{API}/subjects/{subject_id}", headers=clinician)
        assert bare.json()["accuracy"] is None  # only when asked: it replays the trials
        listed = await api.client.get(
            f"{API}/subjects", params={"accuracy": "true"}, headers=clinician
        )
        (row,) = [r for r in listed.json() if r["id"] == subject_id]
        assert row["accuracy"] == one.json()["accuracy"]
        plain = await api.client.get(f"{API}/subjects", headers=clinician)
        assert [r["accuracy"] for r in plain.json()] == [None]  # only when asked: it replays
        return dict(one.json()["accuracy"])

    before = await shown()
    correct, total, switches, wrong = await _pooled(api, clinician, trial_ids, None)
    assert (before["set"], before["version"], before["trials"]) == ("table_i", None, 3)
    assert (before["detected"], before["labelled"], before["false_switches"]) == (
        correct,
        total,
        switches,
    )
    assert before["accuracy"] == pytest.approx(100.0 * correct / total)
    assert before["wrong_mode_s"] == pytest.approx(wrong)
    assert before["detected"] < before["labelled"]  # the outlier: the defaults miss W-SD

    helps = await _propose(api, subject_id, clinician, {"W-SD": 5.0, "SD-W": 4.5})
    assert (await _approve(api, helps["id"], clinician)).status_code == 200
    after = await shown()
    correct, total, switches, _ = await _pooled(api, clinician, trial_ids, helps["id"])
    assert (after["set"], after["version"]) == ("approved", helps["version"])
    assert (after["detected"], after["labelled"], after["false_switches"]) == (
        correct,
        total,
        switches,
    )
    assert after["detected"] > before["detected"]

    # the report's approved column is the same number
    with api.db() as s:
        column = report_accuracy(s, subject=s.get_one(SubjectRow, subject_id), trial_ids=trial_ids)[
            "columns"
        ][1]
    overall = column["counts"]["overall"]
    assert (overall["correct"], overall["total"]) == (after["detected"], after["labelled"])
    assert column["felt"]["false_switches"] == after["false_switches"]

    # a label change is measured again (the cache follows the label revision)
    labels = (await api.client.get(f"{API}/trials/{trial_ids[0]}/labels", headers=clinician)).json()
    deleted = await api.client.delete(f"{API}/labels/{labels[-1]['id']}", headers=clinician)
    assert deleted.status_code in (200, 204), deleted.text
    again = await shown()
    correct, total, _, _ = await _pooled(api, clinician, trial_ids, helps["id"])
    assert (again["detected"], again["labelled"]) == (correct, total)
