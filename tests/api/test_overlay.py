"""The overlay figure: a subject's trials aligned at one kind of labelled transition (issue 20)."""

from __future__ import annotations

import json
from functools import cache
from typing import Any

import pytest

from exotune.core.pipeline import icf_observations, process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial
from exotune.core.types import ICF_OF, Pair, ThresholdSet, Transition
from exotune.server.db.models import SubjectRow
from exotune.server.services.evaluation import subject_trials

from .factories import PASSWORD, make_subject, make_token, make_user
from .helpers import API, Api, acknowledging_stored, bearer
from .trialdata import for_subject

pytestmark = pytest.mark.anyio
CODE = "SIM-001"


@cache
def trials(sample_rate_hz: float = 100.0) -> list[Trial]:
    """Two typical eWALK trials of one simulated subject."""
    cohort = simulate_cohort(
        1, seed=3, exo_model="ewalk", profile="typical", n_trials=2, sample_rate_hz=sample_rate_hz
    )
    return [for_subject(t.trial, CODE) for t in cohort[0][1]]


async def _import(
    api: Api, headers: dict[str, str], subject_id: int, items: list[Trial]
) -> list[int]:
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    ids = []
    for k, trial in enumerate(items):
        response = await api.client.post(
            f"{API}/sessions/{visit.json()['id']}/trials/import",
            files={"file": (f"t{k}.csv", format_trial(trial).encode())},
            headers=headers,
        )
        assert response.status_code == 201, response.text
        ids.append(response.json()["trials"][0]["id"])
    return ids


def _strict(text: str) -> dict[str, Any]:
    def refuse(token: str) -> None:
        raise AssertionError(f"{token} in a figure")

    assert '"bdata"' not in text
    return dict(json.loads(text, parse_constant=refuse))


async def _overlay(api: Api, subject_id: int, query: str, headers: dict[str, str]) -> Any:
    return await api.client.get(
        f"{API}/plots/subjects/{subject_id}/overlay?{query}", headers=headers
    )


def _oracle(
    api: Api, subject_id: int, transition: Transition, thresholds: ThresholdSet
) -> list[float]:
    """The cycle ICF values the core computes, trial by trial, label by label."""
    with api.db() as s:
        subject = s.get_one(SubjectRow, subject_id)
        loaded = subject_trials(s, subject=subject)
        out: list[float] = []
        for _, core in loaded:
            out += icf_observations(
                [process_trial(core, thresholds)], transition
            ).positives.tolist()
    return out


async def _check_every_transition(
    api: Api, subject_id: int, ids: list[int], headers: dict[str, str]
) -> None:
    defaults = ThresholdSet.default("ewalk")
    for t in Transition:
        response = await _overlay(api, subject_id, f"transition={t.value}", headers)
        assert response.status_code == 200, (t, response.text)
        figure = _strict(response.text)
        meta = figure["layout"]["meta"]
        assert meta["transition"] == t.value
        assert meta["trial_ids"] == ids
        assert meta["icf"] == ICF_OF[t].value
        # every instance's ICF marker is the core's cycle ICF
        oracle = _oracle(api, subject_id, t, defaults)
        cycles = [
            tr for tr in figure["data"] if tr["name"].endswith(f"{ICF_OF[t].value} of the cycle")
        ]
        marked = [y for tr in cycles for y in tr["y"]]
        assert sorted(marked) == pytest.approx(sorted(oracle))
        assert [c["value"] for c in meta["cycle_icf"] if c["value"] is not None] == pytest.approx(
            oracle
        )
        # the markers lie on the feature's row: θ for ICF-1, the second row otherwise
        axis = "y" if t.pair is Pair.STAIR_ASCENT else "y2"
        assert {tr.get("yaxis", "y") for tr in cycles} == {axis}
        # one line per instance, coloured per trial, one legend entry per trial
        theta = [
            tr for tr in figure["data"] if tr["mode"] == "lines" and tr.get("yaxis", "y") == "y"
        ]
        assert len(theta) == meta["n_instances"] == len(meta["cycle_icf"])
        legend = [tr["name"] for tr in figure["data"] if tr.get("showlegend") is not False]
        assert sorted(legend) == sorted(
            f"trial {i}" for i in {c["trial_id"] for c in meta["cycle_icf"]}
        )
        for tr in theta:
            assert all(-3.0 - 0.011 <= x <= 3.0 + 0.011 for x in tr["x"])
            assert min(tr["x"]) < 0 < max(tr["x"])  # aligned at the label
        # the threshold in force as a horizontal line with its value
        (line,) = [s for s in figure["layout"]["shapes"] if s.get("name", "").startswith("Table I")]
        assert line["y0"] == line["y1"] == defaults[t]
        assert line["yref"] == axis
        title = figure["layout"]["title"]
        assert CODE in title["text"]
        assert t.value in title["text"]
        assert f"{meta['n_instances']} {t.value} instance" in title["text"]
        assert f"{meta['n_trials']} trial" in title["text"]
        assert title["subtitle"]["text"]
        assert f"{t.value} {defaults[t]:.2f}" in meta["summary"]


async def test_overlay(api: Api) -> None:
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
        other_id = make_subject(s, code="SIM-002").id
    ids = await _import(api, clinician, subject_id, trials())
    (foreign,) = await _import(api, clinician, other_id, [for_subject(trials()[0], "SIM-002")])
    await _check_every_transition(api, subject_id, ids, clinician)

    # one trial only; a narrower window
    one = _strict(
        (
            await _overlay(
                api, subject_id, f"transition=W-SA&window_s=1.5&trial_ids={ids[1]}", clinician
            )
        ).text
    )
    assert one["layout"]["meta"]["trial_ids"] == [ids[1]]
    assert one["layout"]["xaxis"]["range"] == [-1.5, 1.5]
    assert "from 1 trial" in one["layout"]["title"]["text"]

    # approved set in force, a proposal compared (dashed)
    url = f"{API}/subjects/{subject_id}/threshold-sets"
    made = []
    for value in (48.0, 44.0):
        response = await api.client.post(
            url, json={"thresholds": {"W-SA": value}}, headers=clinician
        )
        assert response.status_code == 201, response.text
        made.append(response.json()["id"])
    response = await api.client.post(
        f"{API}/threshold-sets/{made[0]}/approve",
        json={"password": PASSWORD, "meaning": "approved for use"}
        | acknowledging_stored(api, made[0]),
        headers=clinician | {"If-Match": '"2"'},
    )
    assert response.status_code == 200, response.text
    both = _strict(
        (
            await _overlay(
                api, subject_id, f"transition=W-SA&compare_threshold_set_id={made[1]}", clinician
            )
        ).text
    )
    lines = {s["name"]: s for s in both["layout"]["shapes"] if s.get("name")}
    (approved,) = [s for n, s in lines.items() if n.startswith("threshold set v1")]
    (compared,) = [s for n, s in lines.items() if n.startswith("compare: threshold set v2")]
    assert (approved["y0"], approved["line"]["dash"]) == (48.0, "solid")
    assert (compared["y0"], compared["line"]["dash"]) == (44.0, "dash")
    texts = [a["text"] for a in both["layout"]["annotations"]]
    assert {"W-SA 48.00 deg", "W-SA 44.00 deg"} <= set(texts)
    assert "W-SA 48.00°" in both["layout"]["meta"]["summary"]
    subtitle = both["layout"]["title"]["subtitle"]["text"]
    assert "threshold set v1 (approved) (solid), threshold set v2 (proposed) (dashed)" in subtitle

    # the 4xx
    for query, status, words in (
        ("transition=W-X", 422, "W-S, S-W, W-SA, SA-W, W-SD, SD-W"),
        ("", 422, None),
        ("transition=W-SA&window_s=0.2", 422, None),
        ("transition=W-SA&window_s=11", 422, None),
        (
            f"transition=W-SA&trial_ids={ids[0]},{foreign}",
            422,
            f"{foreign} are not trials of subject {CODE}",
        ),
        ("transition=W-SA&trial_ids=1;2", 422, "separated by commas"),
        ("transition=W-SA&compare_threshold_set_id=9999", 404, None),
    ):
        response = await _overlay(api, subject_id, query, clinician)
        assert response.status_code == status, (query, response.text)
        assert response.json()["detail"]
        if words:
            assert words in response.json()["detail"], response.text
    missing = await _overlay(api, 9999, "transition=W-SA", clinician)
    assert missing.status_code == 404
    with api.db() as s:
        empty = make_subject(s, code="SIM-003").id
    none = await _overlay(api, empty, "transition=SD-W", clinician)
    assert none.status_code == 409
    assert "has no labelled SD-W transition" in none.json()["detail"]


async def test_overlay_at_1_khz(api: Api) -> None:
    """A trial sampled at 1 kHz: the curves are thinned, the markers still the core's."""
    with api.db() as s:
        observer = bearer(make_token(s, make_user(s, role="observer")))
        subject_id = make_subject(s, code=CODE).id
    ids = await _import(api, observer, subject_id, trials(1000.0)[:1])
    response = await _overlay(api, subject_id, "transition=W-S&window_s=10", observer)
    assert response.status_code == 200, response.text
    figure = _strict(response.text)
    oracle = _oracle(api, subject_id, Transition.W_S, ThresholdSet.default("ewalk"))
    cycles = [tr for tr in figure["data"] if tr["name"].endswith("ICF-3 of the cycle")]
    assert sorted(y for tr in cycles for y in tr["y"]) == pytest.approx(sorted(oracle))
    assert figure["layout"]["meta"]["trial_ids"] == ids
    for tr in figure["data"]:
        if tr["mode"] == "lines":
            assert 100 < len(tr["x"]) <= 801  # 20 001 samples thinned
