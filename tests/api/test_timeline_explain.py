"""The trial timeline says why: the FSM's decisions, threshold ticks, and one line per outcome.

Through HTTP against a real database (SQLite, and PostgreSQL when reachable): the decisions
and explanations of ``GET /plots/trials/{id}/timeline`` agree with the evaluation endpoint,
count from the trial's start, and come for a second set with ``compare_threshold_set_id``.
"""

from __future__ import annotations

import json
from typing import Any

import pytest

from .factories import make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .trialdata import trial_csv

pytestmark = pytest.mark.anyio
CODE = "SIM-001"


async def _setup(api: Api) -> tuple[dict[str, str], int, int]:
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=clinician
    )
    assert visit.status_code == 201, visit.text
    imported = await api.client.post(
        f"{API}/sessions/{visit.json()['id']}/trials/import",
        files={"file": ("t.csv", trial_csv(CODE).encode())},
        headers=clinician,
    )
    assert imported.status_code == 201, imported.text
    return clinician, subject_id, imported.json()["trials"][0]["id"]


async def _timeline(api: Api, trial_id: int, headers: dict[str, str], **query: Any) -> Any:
    response = await api.client.get(
        f"{API}/plots/trials/{trial_id}/timeline", params=query, headers=headers
    )
    assert response.status_code == 200, response.text
    return json.loads(response.text)


def _trace(figure: dict[str, Any], name: str) -> dict[str, Any]:
    (found,) = (t for t in figure["data"] if t.get("name") == name)
    return found


async def test_decisions_and_explanations_agree_with_the_evaluation(api: Api) -> None:
    clinician, _, trial_id = await _setup(api)
    figure = await _timeline(api, trial_id, clinician)
    meta = figure["layout"]["meta"]
    origin, (lo, hi) = meta["time_origin_s"], meta["window_s"]
    decisions = meta["decisions"]
    assert decisions
    assert {d["kind"] for d in decisions} == {"MHF", "HS", "THR_UP", "THR_DOWN"}
    for d in decisions:  # times from the trial's start, the rule's threshold, its inputs
        assert lo <= d["t"] <= hi + 0.011
        assert d["inputs"]
        assert all(lo <= e["t"] <= d["t"] for e in d["inputs"])
        assert d["text"].startswith(d["icf"])
    table_i = {"W-S": 23.32, "S-W": -4.32, "W-SA": 50.52, "SA-W": 51.21, "W-SD": 10.37}
    for d in decisions:
        if d["transition"] in table_i:
            assert d["threshold"] == pytest.approx(table_i[d["transition"]])

    evaluation = await api.client.get(f"{API}/trials/{trial_id}/evaluation", headers=clinician)
    report = evaluation.json()["trials"][0]
    explanations = meta["explanations"]
    labelled = [e for e in explanations if e["outcome"] != "false_switch"]
    assert len(labelled) == len(report["detections"])
    by_time = sorted(labelled, key=lambda e: e["t"])
    for d, e in zip(report["detections"], by_time, strict=True):
        assert e["t"] == pytest.approx(d["gt_time_s"] - origin)
        assert e["transition"] == d["transition"]
        if d["detected"]:
            assert e["outcome"] == "detected"
            assert e["switch_t"] == pytest.approx(d["detected_time_s"] - origin)
            assert e["decisions"][0]["fired"]
        else:
            assert e["outcome"] in ("missed", "late")
        assert e["text"]
    late = sum(e["outcome"] == "late" for e in explanations)
    false = sum(e["outcome"] == "false_switch" for e in explanations)
    assert false + late == len(report["false_switches"])

    # the threshold in force as a tick on its feature at each judged event
    on_theta = _trace(figure, "threshold on θ angle (Table I defaults)")
    on_velocity = _trace(figure, "threshold on θ̇ velocity (Table I defaults)")
    assert on_theta.get("xaxis", "x") == "x"
    assert on_velocity["xaxis"] == "x2"
    icf1 = [d for d in decisions if d["icf"] == "ICF-1"]
    icf2 = [d for d in decisions if d["icf"] == "ICF-2" and d["value"] is not None]
    icf3 = [d for d in decisions if d["icf"] == "ICF-3"]
    assert len(on_theta["x"]) == len(icf1) + len(icf2)
    assert len(on_velocity["x"]) == len(icf3)
    assert sorted(on_velocity["y"]) == sorted(d["threshold"] for d in icf3)
    assert sorted(on_velocity["x"]) == pytest.approx(sorted(d["event_t"] for d in icf3))
    assert any(d["text"] in h for d in icf3 for h in on_velocity["hovertext"])
    assert meta["compare"] is None

    # a window: its decisions only, the explanations of the whole trial
    window = (await _timeline(api, trial_id, clinician, t0=10, t1=20))["layout"]["meta"]
    assert window["decisions"]
    assert all(10 <= d["t"] <= 20.011 or 10 <= d["event_t"] <= 20.011 for d in window["decisions"])
    assert len(window["decisions"]) < len(decisions)
    assert window["explanations"] == explanations


async def test_a_proposal_beside_the_approved_set(api: Api) -> None:
    clinician, subject_id, trial_id = await _setup(api)
    made = await api.client.post(
        f"{API}/subjects/{subject_id}/threshold-sets",
        json={"thresholds": {"W-SA": 65.0}},  # the top of Ω: no stair ascent is detected
        headers=clinician,
    )
    assert made.status_code == 201, made.text
    proposal = made.json()
    figure = await _timeline(
        api, trial_id, clinician, table_i="true", compare_threshold_set_id=proposal["id"]
    )
    meta = figure["layout"]["meta"]
    compare = meta["compare"]
    assert compare["threshold_set"]["id"] == proposal["id"]
    caption = compare["threshold_set"]["caption"]
    assert caption == f"threshold set v{proposal['version']} (proposed)"

    def w_sa(explanations: list[dict[str, Any]]) -> list[dict[str, Any]]:
        return [e for e in explanations if e["transition"] == "W-SA"]

    shown, other = w_sa(meta["explanations"]), w_sa(compare["explanations"])
    assert shown
    assert [e["t"] for e in shown] == [e["t"] for e in other]  # the same labelled transitions
    assert all(e["outcome"] == "detected" for e in shown)
    for e in other:
        assert e["outcome"] == "missed"
        assert e["text"].startswith(f"missed walk → stair ascent at {e['t']:.2f} s: ICF-1 = ")
        assert "< W-SA 65.00°" in e["text"]
    # the proposal's thresholds are drawn beside the shown set's
    ticks = _trace(figure, f"threshold on θ angle ({caption})")
    assert 65.0 in ticks["y"]
    assert any(d["threshold"] == 65.0 for d in compare["decisions"])

    compare_i = await _timeline(
        api, trial_id, clinician, threshold_set_id=proposal["id"], compare_table_i="true"
    )
    assert compare_i["layout"]["meta"]["compare"]["threshold_set"]["source"] == "table_i"
    assert compare_i["layout"]["meta"]["compare"]["explanations"] == meta["explanations"]

    for query, status in (
        ({"compare_threshold_set_id": 9999}, 404),
        ({"compare_threshold_set_id": proposal["id"], "compare_table_i": "true"}, 422),
    ):
        response = await api.client.get(
            f"{API}/plots/trials/{trial_id}/timeline", params=query, headers=clinician
        )
        assert response.status_code == status, (query, response.text)
