"""Plots: the figure JSON of every /plots endpoint, checked against what the other endpoints say."""

from __future__ import annotations

import asyncio
import json
import math
from functools import cache
from typing import Any

import numpy as np
import pytest

from exotune.core.pipeline import icf_observations, process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial
from exotune.core.tuning import BoConfig, BoState, Observation, grid_axis, surrogate_grid
from exotune.core.types import Pair, ThresholdSet, Transition
from exotune.server.db.models import BoObservationRow, SubjectRow, TuningJobRow
from exotune.server.jobs.runner import run_job
from exotune.server.services.evaluation import subject_trials
from exotune.server.services.plots import MODE_COLOURS
from exotune.server.services.plots.common import counted
from exotune.server.services.plots.jobs import SOURCE_NAMES
from exotune.server.services.plots.surfaces import _cache as surface_cache

from .factories import PASSWORD, make_device, make_subject, make_token, make_user
from .helpers import API, Api, acknowledging_stored, bearer
from .trialdata import for_subject, trial_csv

pytestmark = pytest.mark.anyio
CODE = "SIM-001"


@cache
def outlier_trials() -> list[Trial]:
    """Three trials of a small-step-descent outlier subject (eWALK): tuning W-SD helps."""
    cohort = simulate_cohort(1, seed=1, exo_model="ewalk", profile="outlier", n_trials=3)
    return [t.trial for t in cohort[0][1]]


def _strict(text: str) -> dict[str, Any]:
    """The JSON body, refusing NaN/Infinity tokens; no base64-encoded arrays either."""

    def refuse(token: str) -> None:
        raise AssertionError(f"{token} in a figure")

    assert '"bdata"' not in text
    return dict(json.loads(text, parse_constant=refuse))


async def _figure(api: Api, path: str, headers: dict[str, str]) -> dict[str, Any]:
    response = await api.client.get(f"{API}/plots{path}", headers=headers)
    assert response.status_code == 200, response.text
    figure = _strict(response.text)
    assert set(figure) == {"data", "layout"}
    assert figure["layout"]["title"]["text"]
    return figure


def _trace(figure: dict[str, Any], name: str, axis: str | None = None) -> dict[str, Any]:
    found = [
        t
        for t in figure["data"]
        if t.get("name") == name and (axis is None or t.get("xaxis", "x") == axis)
    ]
    assert len(found) == 1, (name, axis, [t.get("name") for t in figure["data"]])
    return found[0]


def _samples(figure: dict[str, Any], axis: str) -> list[dict[str, Any]]:
    """The BO samples drawn on ``axis``, in order: number, x, y, source name, marker symbol.

    One trace per source (so that its legend entry shows its marker), markers only: a line
    through the samples in order tangled across the map (issue 20 #7).
    """
    traces = [
        t
        for t in figure["data"]
        if t["name"].startswith("BO sample: ") and t.get("xaxis", "x") == axis
    ]
    points = []
    for t in traces:
        assert "lines" not in t["mode"]
        assert isinstance(t["marker"]["symbol"], str)  # one shape per trace = its legend's
        for k, x, y in zip(t["text"], t["x"], t["y"], strict=True):
            points.append({"k": int(k), "x": x, "y": y, "trace": t})
    assert len({t["name"] for t in traces}) == len(traces)
    return sorted(points, key=lambda p: p["k"])


async def _import(
    api: Api, headers: dict[str, str], subject_id: int, texts: list[str]
) -> list[int]:
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    ids = []
    for k, text in enumerate(texts):
        response = await api.client.post(
            f"{API}/sessions/{visit.json()['id']}/trials/import",
            files={"file": (f"t{k}.csv", text.encode())},
            headers=headers,
        )
        assert response.status_code == 201, response.text
        ids.append(response.json()["trials"][0]["id"])
    return ids


async def _run_job(
    api: Api, headers: dict[str, str], subject_id: int, method: str, pair: str = "W-SD/SD-W"
) -> Any:
    """A W-SD (or ``pair``) job of ``method`` run by the one job function (not in a worker)."""
    with api.db() as s:
        job = TuningJobRow(
            subject_id=subject_id,
            method=method,
            pair=pair,
            params={"iterations": 6, "seed": 1},
            status="queued",
            progress={},
        )
        s.add(job)
        s.flush()
        job_id = job.id
    await asyncio.to_thread(run_job, api.app.state.settings, job_id)
    response = await api.client.get(f"{API}/tuning-jobs/{job_id}", headers=headers)
    assert response.json()["status"] == "succeeded", response.text
    return response.json()


async def test_trial_timeline(api: Api) -> None:
    with api.db() as s:
        observer = bearer(make_token(s, make_user(s, role="observer")))
        subject_id = make_subject(s, code=CODE).id
    (trial_id,) = await _import(api, observer, subject_id, [trial_csv(CODE)])

    figure = await _figure(api, f"/trials/{trial_id}/timeline?max_points=300", observer)
    layout = figure["layout"]
    assert layout["meta"]["threshold_set"]["source"] == "table_i"
    n = layout["meta"]["n_samples"]
    assert layout["meta"]["step"] == math.ceil(n / 300)
    for name, axis, title in (
        ("θ angle", "x", "θ (deg)"),
        ("θ̇ velocity", "x2", "θ̇ (deg/s)"),
        ("GRF", "x3", "GRF (device units)"),
    ):
        trace = _trace(figure, name)
        assert trace["type"] == "scatter"
        assert trace.get("xaxis", "x") == axis
        assert 2 <= len(trace["x"]) <= 300
        assert len(trace["x"]) == len(trace["y"])
        assert layout["yaxis" + axis[1:]]["title"]["text"] == title
    assert layout["xaxis4"]["title"]["text"].endswith("(s)")
    for name in ("MHF", "HS", "THR up", "THR down"):
        assert _trace(figure, name)["mode"] == "markers"
    assert len(_trace(figure, "MHF")["x"]) > 20  # a minute of walking, sitting and stairs
    origin = layout["meta"]["time_origin_s"]
    samples = await api.client.get(
        f"{API}/trials/{trial_id}/samples?max_points=300", headers=observer
    )
    assert _trace(figure, "θ angle")["y"] == pytest.approx(samples.json()["thigh_angle_deg"])
    assert _trace(figure, "GRF")["x"] == pytest.approx(
        [t - origin for t in samples.json()["time_s"]]
    )
    full = await _figure(api, f"/trials/{trial_id}/timeline?t0=5&t1=15&max_points=5000", observer)
    velocity = _trace(full, "θ̇ velocity")
    assert full["layout"]["meta"]["step"] == 1
    assert len(velocity["x"]) == 1001  # 100 Hz, both ends included
    for name in ("THR up", "THR down"):  # θ̇ at the band entry is the ICF-3 of the event
        marks = _trace(full, name)
        assert marks["x"]
        at = np.searchsorted(velocity["x"], marks["x"])
        assert np.asarray(velocity["y"])[at] == pytest.approx(marks["y"])

    # mode bands: one bar trace per mode, GT and FSM rows, one palette
    bands = {t["name"]: t for t in figure["data"] if t["type"] == "bar"}
    assert set(bands) == {"walk", "sit", "stair ascent", "stair descent"}
    assert {b["marker"]["color"] for b in bands.values()} == set(MODE_COLOURS.values())
    rows = {y for b in bands.values() for y in b["y"]}
    assert rows == {"labels (GT)", "FSM replay"}
    assert layout["yaxis4"]["categoryarray"] == ["FSM replay", "labels (GT)"]
    labels = (await api.client.get(f"{API}/trials/{trial_id}/labels", headers=observer)).json()
    gt = sorted(
        (base, name)
        for name, b in bands.items()
        for base, row in zip(b["base"], b["y"], strict=True)
        if row == "labels (GT)"
    )
    expected_gt = [(x["corrected_t_s"] - origin, x["mode"].replace("_", " ")) for x in labels]
    assert [name for _, name in gt] == [name for _, name in expected_gt]
    assert [base for base, _ in gt] == pytest.approx([t for t, _ in expected_gt], abs=0.011)
    duration = layout["xaxis4"]["range"][1] - layout["xaxis4"]["range"][0]
    assert sum(
        w
        for b in bands.values()
        for w, row in zip(b["x"], b["y"], strict=True)
        if row == "FSM replay"
    ) == pytest.approx(duration)  # the FSM has a mode at every sample

    # detected/missed markers are the evaluation endpoint's detections
    evaluation = await api.client.get(f"{API}/trials/{trial_id}/evaluation", headers=observer)
    assert evaluation.status_code == 200, evaluation.text
    detections = evaluation.json()["trials"][0]["detections"]
    detected = _trace(figure, "detected")
    expected = [d["detected_time_s"] - origin for d in detections if d["detected"]]
    assert detected["x"] == pytest.approx(expected)
    missed = _trace(figure, "missed")
    assert len(missed["x"]) == sum(not d["detected"] for d in detections)
    # a missed ✖ stands where the detection is missing, not under the label's own marker
    assert set(missed["y"]) <= {"FSM replay"}
    expected_missed = [d["gt_time_s"] - origin for d in detections if not d["detected"]]
    assert missed["x"] == pytest.approx(expected_missed)
    for name, bar in bands.items():  # each interval carries its mode's name: not colour alone
        assert bar["text"] == [name] * len(bar["x"])
        assert bar["textposition"] == "inside"
    first = next(d for d in detections if d["detected"])
    assert f"delay {first['delay_s']:+.2f} s" in detected["hovertext"][0]

    window = await _figure(api, f"/trials/{trial_id}/timeline?t0=10&t1=20", observer)
    theta = _trace(window, "θ angle")
    assert 10.0 <= min(theta["x"])
    assert max(theta["x"]) <= 20.0
    assert all(10.0 <= x <= 20.05 for x in _trace(window, "MHF")["x"])
    assert window["layout"]["xaxis4"]["range"][0] >= 10.0

    for query, status in (
        ("?t0=20&t1=10", 422),
        ("?t0=500", 422),
        ("?max_points=1", 422),
        ("?threshold_set_id=9999", 404),
    ):
        response = await api.client.get(
            f"{API}/plots/trials/{trial_id}/timeline{query}", headers=observer
        )
        assert response.status_code == status, (query, response.text)
        assert response.json()["detail"]
    missing = await api.client.get(f"{API}/plots/trials/9999/timeline", headers=observer)
    assert missing.status_code == 404
    assert missing.json()["detail"] == "There is no trial with id 9999."


async def test_trial_timeline_for_review(api: Api) -> None:
    """Disagreement intervals, Table I on demand, and a fresh figure after every label edit."""
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
    (trial_id,) = await _import(api, clinician, subject_id, [trial_csv(CODE)])
    url = f"/trials/{trial_id}/timeline"

    figure = await _figure(api, url, clinician)
    meta = figure["layout"]["meta"]
    origin = meta["time_origin_s"]
    spans = meta["disagreements"]
    assert spans == sorted(spans, key=lambda d: d["t0"])
    assert all(d["t0"] < d["t1"] and d["gt"] != d["fsm"] for d in spans)
    assert {d["gt"] for d in spans} <= {"walk", "sit", "stair_ascent", "stair_descent"}
    labels = (await api.client.get(f"{API}/trials/{trial_id}/labels", headers=clinician)).json()
    evaluation = await api.client.get(f"{API}/trials/{trial_id}/evaluation", headers=clinician)
    for d in evaluation.json()["trials"][0]["detections"]:
        if not d["detected"] or abs(d["delay_s"]) < 0.02:
            continue
        # from the label to the FSM's switch (a late detection), or the other way round
        gt, fsm = d["gt_time_s"] - origin, d["detected_time_s"] - origin
        expected = pytest.approx(sorted([gt, fsm]), abs=0.011)
        assert any([x["t0"], x["t1"]] == expected for x in spans), (d, spans)
    # the windowed figure carries the same (whole-trial) intervals
    window = await _figure(api, f"{url}?t0=10&t1=20", clinician)
    assert window["layout"]["meta"]["disagreements"] == spans

    # a label edit changes the next figure (nothing is served from before the edit)
    moved = labels[1]
    response = await api.client.patch(
        f"{API}/labels/{moved['id']}", json={"t_s": moved["pressed_t_s"] - 3.0}, headers=clinician
    )
    assert response.status_code == 200, response.text
    after = (await _figure(api, url, clinician))["layout"]["meta"]["disagreements"]
    assert after != spans
    assert any(abs(d["t0"] - (moved["corrected_t_s"] - 3.0 - origin)) <= 0.011 for d in after)

    # Table I on demand, even with an approved set (the default then)
    made = await api.client.post(
        f"{API}/subjects/{subject_id}/threshold-sets",
        json={"thresholds": {"W-SD": 9.0}},
        headers=clinician,
    )
    assert made.status_code == 201, made.text
    await _approve(api, made.json()["id"], clinician, 1)
    default = await _figure(api, url, clinician)
    assert default["layout"]["meta"]["threshold_set"]["id"] == made.json()["id"]
    table_i = await _figure(api, f"{url}?table_i=true", clinician)
    assert table_i["layout"]["meta"]["threshold_set"] == {
        "id": None,
        "source": "table_i",
        "caption": "Table I defaults",
    }
    both = await api.client.get(
        f"{API}/plots{url}?table_i=true&threshold_set_id={made.json()['id']}", headers=clinician
    )
    assert both.status_code == 422
    assert "not both" in both.json()["detail"]


async def _approve(api: Api, set_id: int, headers: dict[str, str], version: int) -> None:
    response = await api.client.post(
        f"{API}/threshold-sets/{set_id}/approve",
        json={"password": PASSWORD, "meaning": "approved for use"}
        | acknowledging_stored(api, set_id),
        headers=headers | {"If-Match": f'"{version}"'},
    )
    assert response.status_code == 200, response.text


async def test_icf_and_threshold_history(api: Api) -> None:
    with api.db() as s:
        user = make_user(s, role="clinician")
        clinician = bearer(make_token(s, user))
        subject_id = make_subject(s, code=CODE).id
    await _import(api, clinician, subject_id, [trial_csv(CODE)])
    url = f"{API}/subjects/{subject_id}/threshold-sets"
    ids = []
    for value in (9.0, 11.0, 12.0):
        response = await api.client.post(
            url, json={"thresholds": {"W-SD": value}}, headers=clinician
        )
        assert response.status_code == 201, response.text
        ids.append(response.json()["id"])
    await _approve(api, ids[0], clinician, 3)
    rejected = await api.client.post(
        f"{API}/threshold-sets/{ids[1]}/reject", json={"reason": "too high"}, headers=clinician
    )
    assert rejected.status_code == 200, rejected.text
    await _approve(api, ids[2], clinician, 3)  # v1 is superseded

    history = await _figure(api, f"/subjects/{subject_id}/threshold-history", clinician)
    w_sd = {t["name"]: t for t in history["data"] if t.get("xaxis") == "x5"}
    assert (w_sd["superseded"]["x"], w_sd["superseded"]["y"]) == ([1], [9.0])
    assert (w_sd["rejected"]["x"], w_sd["rejected"]["y"]) == ([2], [11.0])
    assert (w_sd["approved"]["x"], w_sd["approved"]["y"]) == ([3], [12.0])
    assert "proposed" not in w_sd
    assert user.email in w_sd["approved"]["hovertext"][0]
    assert "approved for use" in w_sd["approved"]["hovertext"][0]
    assert w_sd["W-SD"]["y"] == [9.0, 11.0, 12.0]
    table_i = [s for s in history["layout"]["shapes"] if s["name"] == "Table I default"]
    assert [s["y0"] for s in table_i] == [ThresholdSet.default("ewalk")[t] for t in Transition]
    assert history["layout"]["xaxis5"]["title"]["text"] == "version"
    assert history["layout"]["title"]["text"].endswith("(3 versions)")
    for k, t in enumerate(Transition, start=1):  # every value and Table I default inside
        shown = [
            v for tr in history["data"] if tr.get("xaxis", "x") == f"x{_n(k)}" for v in tr["y"]
        ]
        _inside(
            history["layout"][f"yaxis{_n(k)}"]["range"], [*shown, ThresholdSet.default("ewalk")[t]]
        )

    # ICF: default = the approved set (v3); compare with the rejected v2 as "new"
    figure = await _figure(
        api, f"/subjects/{subject_id}/icf?compare_threshold_set_id={ids[1]}", clinician
    )
    shapes = figure["layout"]["shapes"]
    current = [s for s in shapes if s["name"].startswith("current")]
    new = [s for s in shapes if s["name"].startswith("new")]
    approved = ThresholdSet.default("ewalk").with_values({Transition.W_SD: 12.0})
    assert [s["x0"] for s in current] == [approved[t] for t in Transition]
    assert all(s["x0"] == s["x1"] for s in current)
    assert new[4]["x0"] == 11.0
    assert current[0]["name"] == "current: threshold set v3 (approved)"
    assert "(1 labelled trial)" in figure["layout"]["title"]["text"]
    labels = {a.get("name"): a for a in figure["layout"]["annotations"] if a.get("name")}
    for k, t in enumerate(Transition, start=1):
        lines = [s for s in shapes if s["xref"] == f"x{_n(k)}"]
        assert len(lines) == 2
        values = [s["x0"] for s in lines]
        points = [
            v for tr in figure["data"] if tr.get("xaxis", "x") == f"x{_n(k)}" for v in tr["x"]
        ]
        _inside(figure["layout"][f"xaxis{_n(k)}"]["range"], [*values, *points])
        places = set()
        for line in lines:  # each line's value written on it, level, inside its panel
            label = labels[f"{line['name']}: {t.value}"]
            assert label["x"] == line["x0"]
            assert label["text"] == f"{line['x0']:.4g} {'deg/s' if t.pair is Pair.SIT else 'deg'}"
            assert label.get("textangle", 0) == 0
            assert label["yref"] == f"y{_n(k)} domain"
            assert label["font"]["size"] >= 11
            assert (label["y"], label["yanchor"]) in ((1.0, "top"), (0.0, "bottom"))
            places.add(label["y"])
        assert len(places) == 2  # current at the top, new at the bottom: never on each other
    with api.db() as s:
        subject = s.get_one(SubjectRow, subject_id)
        processed = [
            process_trial(core, approved) for _, core in subject_trials(s, subject=subject)
        ]
    for k, t in enumerate(Transition, start=1):
        oracle = icf_observations(processed, t)
        axis = "x" if k == 1 else f"x{k}"
        cycles = _trace(figure, f"{t.value}: {t.value} cycles", axis)
        assert cycles["type"] == "box"
        assert cycles["x"] == pytest.approx(oracle.positives.tolist())
        assert len(cycles["x"]) >= 1
        steady = next(tr for tr in figure["data"] if tr["name"].startswith(f"{t.value}: steady"))
        assert sorted(steady["x"]) == pytest.approx(sorted(oracle.negatives.tolist()))
        assert figure["layout"][f"xaxis{'' if k == 1 else k}"]["title"]["text"].startswith("ICF")
        assert cycles["marker"]["color"] == MODE_COLOURS[t.target]

    for path, status in (
        (f"/subjects/{subject_id}/icf?threshold_set_id=9999", 404),
        ("/subjects/9999/icf", 404),
        ("/subjects/9999/threshold-history", 404),
    ):
        response = await api.client.get(f"{API}/plots{path}", headers=clinician)
        assert response.status_code == status, (path, response.text)
    with api.db() as s:
        empty = make_subject(s).id
    unlabelled = await api.client.get(f"{API}/plots/subjects/{empty}/icf", headers=clinician)
    assert unlabelled.status_code == 409
    assert "no labelled trials" in unlabelled.json()["detail"]
    nothing = await _figure(api, f"/subjects/{empty}/threshold-history", clinician)
    assert "no threshold sets yet" in nothing["layout"]["annotations"][-1]["text"]
    assert nothing["layout"]["title"]["text"].endswith("(0 versions)")
    one = await api.client.post(
        f"{API}/subjects/{empty}/threshold-sets",
        json={"thresholds": {"W-SD": 12.0}},
        headers=clinician,
    )
    assert one.status_code == 201, one.text
    single = await _figure(api, f"/subjects/{empty}/threshold-history", clinician)
    assert single["layout"]["title"]["text"].endswith("(1 version)")


def _n(k: int) -> str:
    """Subplot ``k``'s axis suffix: "", "2", "3", …"""
    return "" if k == 1 else str(k)


def _inside(axis_range: list[float], values: list[float]) -> None:
    """Every value inside the axis range, at least 4 % of the span from either edge."""
    low, high = axis_range
    margin = 0.04 * (high - low)
    for v in values:
        assert low + margin <= v <= high - margin, (axis_range, v)


def test_counted_says_one_in_the_singular() -> None:
    assert [counted(n, "version") for n in (0, 1, 2)] == ["0 versions", "1 version", "2 versions"]
    assert counted(1, "labelled trial") == "1 labelled trial"


async def test_tuning_job_plots(api: Api) -> None:
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
    texts = [format_trial(for_subject(trial, CODE)) for trial in outlier_trials()]
    await _import(api, clinician, subject_id, texts)
    bo = await _run_job(api, clinician, subject_id, "bo")
    gsa = await _run_job(api, clinician, subject_id, "gsa")

    # accuracy: the bars are the result's before/after accuracies
    figure = await _figure(api, f"/tuning-jobs/{bo['id']}/accuracy", clinician)
    names = [t.value for t in Transition] + ["overall"]
    bars = [t for t in figure["data"] if t["type"] == "bar"]
    for trace, key in zip(bars, ("before", "after"), strict=True):
        report = bo["result"][key]
        counts = [report["transitions"][n] for n in names[:-1]] + [report["overall"]]
        assert trace["orientation"] == "h"
        assert trace["name"].startswith(key)
        assert trace["y"] == names
        assert trace["x"] == [c["accuracy"] if c["total"] else None for c in counts]
        assert trace["text"] == [
            f"{c['correct']} of {c['total']}" if c["total"] else "" for c in counts
        ]
        # one colour per series: the legend's swatch is what the bars are drawn in
        assert isinstance(trace["marker"]["color"], str)
    assert bars[0]["marker"]["color"] != bars[1]["marker"]["color"]
    layout = figure["layout"]
    assert layout["title"]["text"] == "Accuracy before and after tuning"  # short: not cut
    n = len(bo["result"]["before"]["trials"])
    trials = "1 evaluation trial" if n == 1 else f"{n} evaluation trials"
    assert layout["title"]["subtitle"]["text"] == f"job {bo['id']}, BO W-SD/SD-W, on {trials}"
    assert layout["xaxis"]["range"][1] > 100  # room for the count beside a full bar

    # convergence: J per evaluation and a non-increasing best so far, as stored
    figure = await _figure(api, f"/tuning-jobs/{bo['id']}/convergence", clinician)
    best = _trace(figure, "best so far")
    evaluated = {}  # one trace, and one marker shape, per source: the legend shows each
    for trace in figure["data"]:
        if trace["name"].startswith("J of the evaluation: "):
            assert isinstance(trace["marker"]["symbol"], str)
            evaluated |= {
                x: (y, trace["name"]) for x, y in zip(trace["x"], trace["y"], strict=True)
            }
    assert sorted(evaluated) == best["x"] == list(range(1, 7))
    assert [evaluated[k][0] for k in best["x"]] == [row["j"] for row in bo["trace"]]
    assert [evaluated[k][1] for k in best["x"]] == [
        f"J of the evaluation: {SOURCE_NAMES[row['source']]}" for row in bo["trace"]
    ]
    assert best["y"] == [row["best_j"] for row in bo["trace"]]
    assert all(b <= a for a, b in zip(best["y"], best["y"][1:], strict=False))
    assert figure["layout"]["title"]["text"] == "Convergence of J"  # short: not cut
    assert figure["layout"]["title"]["subtitle"]["text"] == (
        f"job {bo['id']}, BO W-SD/SD-W: 6 of 6 evaluations (succeeded)"
    )
    assert figure["layout"]["legend"]["orientation"] == "h"  # under the plot, not beside it

    # surrogate: the samples in order, the GP surface of a faithful rebuild, GSA's own grid
    figure = await _figure(api, f"/tuning-jobs/{bo['id']}/surrogate", clinician)
    for axis in ("x", "x2", "x3"):
        samples = _samples(figure, axis)
        assert [p["x"] for p in samples] == [row["thresholds"][0] for row in bo["trace"]]
        assert [p["y"] for p in samples] == [row["thresholds"][1] for row in bo["trace"]]
        assert [p["k"] for p in samples] == list(range(1, 7))
        for p, row in zip(samples, bo["trace"], strict=True):
            assert p["trace"]["name"] == f"BO sample: {SOURCE_NAMES[row['source']]}"
    _marks_in_view(figure, ("x", "x2", "x3"))
    _colour_bars(figure, grid="J (grid)", mean="surrogate mean", acquisition="acquisition")
    history = [Observation(tuple(r["thresholds"]), r["j"], r["source"]) for r in bo["trace"]]
    warm = tuple((o.x, o.source) for o in history if o.source in ("current", "sba"))
    assert warm == tuple((o.x, o.source) for o in history[: len(warm)])
    expected = surrogate_grid(
        BoState(BoConfig(Pair.STAIR_DESCENT, iterations=6, seed=1), warm, tuple(history))
    )
    mean = _trace(figure, "surrogate mean")
    assert mean["type"] == "heatmap"
    assert np.allclose(mean["z"], expected.mean, rtol=1e-6, atol=1e-9)
    assert np.allclose(_trace(figure, "acquisition")["z"], expected.acquisition, atol=1e-9)
    axis = grid_axis(Pair.STAIR_DESCENT)
    gsa_z = np.full((len(axis), len(axis)), np.nan)
    for row in gsa["trace"]:
        x, y = row["thresholds"]
        gsa_z[np.argmin(abs(axis - y)), np.argmin(abs(axis - x))] = row["j"]
    grid = _trace(figure, "J (grid)")
    assert np.allclose(np.array(grid["z"], dtype=float), gsa_z, atol=1e-12)
    assert grid["x"] == axis.tolist()
    assert figure["layout"]["xaxis"]["title"]["text"] == "W-SD threshold (deg)"
    assert figure["layout"]["yaxis"]["title"]["text"] == "SD-W threshold (deg)"
    assert "title" not in figure["layout"]["yaxis2"]  # one y title per row: the others met
    assert "title" not in figure["layout"]["yaxis3"]  # the colour bar on their left

    # a finished job's figure is kept (it took seconds a visit), until its trials' labels change
    url = str(api.app.state.engine.url)

    def cached() -> set[tuple[Any, ...]]:
        return {k for k in surface_cache if k[:2] == (url, bo["id"])}

    kept = cached()
    assert len(kept) == 1
    assert await _figure(api, f"/tuning-jobs/{bo['id']}/surrogate", clinician) == figure
    assert cached() == kept
    trial_id = next(iter(bo["label_revisions"]))
    label = (await api.client.get(f"{API}/trials/{trial_id}/labels", headers=clinician)).json()[0]
    moved = await api.client.patch(
        f"{API}/labels/{label['id']}", json={"t_s": label["pressed_t_s"] + 0.01}, headers=clinician
    )
    assert moved.status_code == 200, moved.text
    await _figure(api, f"/tuning-jobs/{bo['id']}/surrogate", clinician)
    assert len(cached() - kept) == 1

    # a GSA job shows its own grid
    figure = await _figure(api, f"/tuning-jobs/{gsa['id']}/surrogate", clinician)
    assert np.allclose(np.array(_trace(figure, "J (grid)")["z"], dtype=float), gsa_z)
    proposed = _trace(figure, "proposed thresholds")
    tuned = gsa["result"]["thresholds"]["thresholds"]
    assert (proposed["x"], proposed["y"]) == ([tuned["W-SD"]], [tuned["SD-W"]])

    # while running (observations stored so far) and before anything is known
    with api.db() as s:
        running = TuningJobRow(
            subject_id=subject_id,
            method="bo",
            pair="W-SD/SD-W",
            params={"iterations": 6, "seed": 1},
            status="running",
            progress={"iteration": 2, "total": 6},
        )
        sba = TuningJobRow(subject_id=subject_id, method="sba", pair="W-SD/SD-W", status="queued")
        s.add_all([running, sba])
        s.flush()
        for row in bo["trace"][:2]:
            s.add(
                BoObservationRow(
                    job_id=running.id,
                    iteration=row["iteration"],
                    x=row["thresholds"],
                    y=row["j"],
                    source=row["source"],
                )
            )
        running_id, sba_id = running.id, sba.id
    figure = await _figure(api, f"/tuning-jobs/{running_id}/convergence", clinician)
    assert _trace(figure, "best so far")["y"] == [r["best_j"] for r in bo["trace"][:2]]
    assert "2 of 6" in figure["layout"]["title"]["subtitle"]["text"]
    samples = _samples(await _figure(api, f"/tuning-jobs/{running_id}/surrogate", clinician), "x2")
    assert len(samples) == 2
    for path, status, words in (
        (f"/tuning-jobs/{running_id}/accuracy", 409, "is running"),
        (f"/tuning-jobs/{sba_id}/surrogate", 409, "SBA evaluates no objective"),
        (f"/tuning-jobs/{sba_id}/convergence", 409, "SBA evaluates no objective"),
        (f"/tuning-jobs/{sba_id}/accuracy", 409, "is queued"),
        ("/tuning-jobs/9999/accuracy", 404, "There is no tuning job with id 9999."),
        ("/tuning-jobs/9999/surrogate", 404, "There is no tuning job"),
        ("/tuning-jobs/9999/convergence", 404, "There is no tuning job"),
    ):
        response = await api.client.get(f"{API}/plots{path}", headers=clinician)
        assert response.status_code == status, (path, response.text)
        assert words in response.json()["detail"]


def _marks_in_view(figure: dict[str, Any], axes: tuple[str, ...]) -> None:
    """The proposal is drawn under BO's best star, hollow and larger, on every panel."""
    for axis in axes:
        names = [t["name"] for t in figure["data"] if t.get("xaxis", "x") == axis]
        assert names.index("proposed thresholds") < names.index("lowest J of BO")
        proposed = _trace(figure, "proposed thresholds", axis)["marker"]
        star = _trace(figure, "lowest J of BO", axis)["marker"]
        assert proposed["symbol"].endswith("-open")
        assert proposed["size"] > star["size"]


def _colour_bars(figure: dict[str, Any], *, grid: str, mean: str, acquisition: str) -> None:
    """Every panel has its colour bar, titled with what it shows and its unit, at its right;
    the grid's and the mean's span one range (both are J)."""
    layout = figure["layout"]
    axes = {}
    for name in (grid, mean, acquisition):
        heatmap = _trace(figure, name)
        axes[name] = layout[heatmap["coloraxis"]]
        bar = axes[name]["colorbar"]
        assert "no unit" in bar["title"]["text"]
        x_axis = "xaxis" + heatmap["xaxis"][1:]
        assert layout[x_axis]["domain"][1] <= bar["x"]  # right of its own panel …
        k = int(heatmap["xaxis"][1:] or 1)
        if k % 3:  # … and left of the next one's
            assert bar["x"] < layout[f"xaxis{k + 1}"]["domain"][0]
    assert len({_trace(figure, n)["coloraxis"] for n in axes}) == 3
    assert axes[grid]["cmin"] == axes[mean]["cmin"]
    assert axes[grid]["cmax"] == axes[mean]["cmax"]
    assert "J" in axes[grid]["colorbar"]["title"]["text"]
    assert "LCB" in axes[acquisition]["colorbar"]["title"]["text"]


def _in_group(figure: dict[str, Any], pair: Pair, name: str) -> dict[str, Any]:
    found = [t for t in figure["data"] if t["name"] == name and t["legendgroup"] == pair.value]
    assert len(found) == 1, (pair, name)
    return found[0]


async def test_all_pairs_job_plots(api: Api) -> None:
    """A job of pair "all": convergence and surfaces per pair, accuracy of the whole run."""
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
    texts = [format_trial(for_subject(trial, CODE)) for trial in outlier_trials()]
    await _import(api, clinician, subject_id, texts)
    bo = await _run_job(api, clinician, subject_id, "bo", "all")
    gsa = await _run_job(api, clinician, subject_id, "gsa", "all")
    pairs = list(Pair)

    figure = await _figure(api, f"/tuning-jobs/{bo['id']}/accuracy", clinician)
    assert "BO all pairs" in figure["layout"]["title"]["subtitle"]["text"]
    overall = [trace["x"][-1] for trace in figure["data"]]
    assert overall == [bo["result"][k]["overall"]["accuracy"] for k in ("before", "after")]

    figure = await _figure(api, f"/tuning-jobs/{bo['id']}/convergence", clinician)
    assert figure["layout"]["meta"]["pairs"] == [p.value for p in pairs]
    for k, pair in enumerate(pairs):
        rows = [r for r in bo["trace"] if r["pair"] == pair.value]
        j = _in_group(figure, pair, "J of the evaluation")
        assert j["marker"]["symbol"] == "circle"  # one shape: its legend entry's
        assert j["legendgrouptitle"]["text"] == pair.value
        assert j["x"] == list(range(6 * k + 1, 6 * k + 7))
        assert j["y"] == [r["j"] for r in rows]
        assert j["marker"]["color"] == MODE_COLOURS[pair.transitions[0].target]
        best = _in_group(figure, pair, "best so far")
        assert best["y"] == [r["best_j"] for r in rows]  # each pair's best starts afresh
        chosen = _in_group(figure, pair, "J of the proposed thresholds")
        assert chosen["y"] == [bo["result"]["best_j_by_pair"][pair.value]] * 2

    figure = await _figure(api, f"/tuning-jobs/{bo['id']}/surrogate", clinician)
    for k, pair in enumerate(pairs):
        rows = [r for r in bo["trace"] if r["pair"] == pair.value]
        history = [Observation(tuple(r["thresholds"]), r["j"], r["source"]) for r in rows]
        warm = tuple((o.x, o.source) for o in history)
        expected = surrogate_grid(
            BoState(BoConfig(pair, iterations=6, seed=1), warm, tuple(history))
        )  # noqa: E501
        mean = _trace(figure, f"{pair.value}: surrogate mean")
        assert mean["xaxis"] == f"x{3 * k + 2}"
        assert np.allclose(mean["z"], expected.mean, rtol=1e-6, atol=1e-9)
        samples = _samples(figure, f"x{3 * k + 3}")
        assert [p["x"] for p in samples] == [r["thresholds"][0] for r in rows]
        axes = ("x" if k == 0 else f"x{3 * k + 1}", f"x{3 * k + 2}", f"x{3 * k + 3}")
        _marks_in_view(figure, axes)
        _colour_bars(
            figure,
            grid=f"{pair.value}: J (grid)",
            mean=f"{pair.value}: surrogate mean",
            acquisition=f"{pair.value}: acquisition",
        )
        assert _trace(figure, f"{pair.value}: J (grid)")["x"] == grid_axis(pair).tolist()
        go_t = pair.transitions[0].value
        title = figure["layout"][f"xaxis{'' if k == 0 else 3 * k + 1}"]["title"]["text"]
        assert title.startswith(f"{go_t} threshold")

    figure = await _figure(api, f"/tuning-jobs/{gsa['id']}/surrogate", clinician)
    tuned = gsa["result"]["thresholds"]["thresholds"]
    for k, pair in enumerate(pairs):
        axis = grid_axis(pair)
        z = np.full((len(axis), len(axis)), np.nan)
        for row in (r for r in gsa["trace"] if r["pair"] == pair.value):
            x, y = row["thresholds"]
            z[np.argmin(abs(axis - y)), np.argmin(abs(axis - x))] = row["j"]
        grid = _trace(figure, f"{pair.value}: J (grid)")
        assert grid["xaxis"] == ("x" if k == 0 else f"x{k + 1}")
        assert np.allclose(np.array(grid["z"], dtype=float), z, atol=1e-12, equal_nan=True)
        go_t, back = pair.transitions
        proposed = _trace(figure, "proposed thresholds", "x" if k == 0 else f"x{k + 1}")
        assert (proposed["x"], proposed["y"]) == ([tuned[go_t.value]], [tuned[back.value]])


PLOT_PATHS = (
    "/plots/trials/1/timeline",
    "/plots/subjects/1/icf",
    "/plots/subjects/1/threshold-history",
    "/plots/tuning-jobs/1/accuracy",
    "/plots/tuning-jobs/1/surrogate",
    "/plots/tuning-jobs/1/convergence",
)


async def test_plots_need_a_logged_in_user(api: Api) -> None:
    with api.db() as s:
        _device, device_token = make_device(s)
        observer = bearer(make_token(s, make_user(s, role="observer")))
    for path in PLOT_PATHS:
        anonymous = await api.client.get(f"{API}{path}")
        assert anonymous.status_code == 401, path
        device = await api.client.get(f"{API}{path}", headers=bearer(device_token))
        assert device.status_code == 401, path
        user = await api.client.get(f"{API}{path}", headers=observer)
        assert user.status_code == 404, path  # past authorization: nothing with id 1 exists
