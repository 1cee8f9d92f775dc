"""Trial review (#/trials/<id>): timeline, disagreement jumps, label corrections, evaluation."""

from __future__ import annotations

import io
import json
from datetime import datetime
from typing import Any
from urllib.parse import parse_qs, urlsplit

import httpx
import numpy as np
import pytest
from playwright.sync_api import Page, Request, expect

from exotune.core.sim import simulate_cohort
from exotune.core.types import MODES, Mode

from .conftest import DemoServer, allow_console_errors, login, screenshot

SIGNALS = ("θ angle", "θ̇ velocity", "GRF")


def hook(page: Page, name: str) -> Any:
    return page.locator(f'[data-hook="{name}"]')


def trial_of(client: httpx.Client, code: str, index: int = 0) -> int:
    """The id of the ``index``-th demo trial of subject ``code``."""
    sessions = client.get("/sessions").json()
    visit = next(s for s in sessions if s["subject_code"] == code)
    return int(client.get(f"/sessions/{visit['id']}").json()["trials"][index]["id"])


def query_of(request: Request) -> dict[str, str]:
    return {k: v[0] for k, v in parse_qs(urlsplit(request.url).query).items()}


def is_timeline(request: Request, trial_id: int) -> bool:
    return request.method == "GET" and f"/plots/trials/{trial_id}/timeline" in request.url


def open_trial(page: Page, demo_server: DemoServer, trial_id: int) -> None:
    login(page, demo_server, "clinician")
    page.goto(f"/#/trials/{trial_id}")
    expect(page.locator("main")).to_have_attribute("data-ready", "trial")
    expect(hook(page, "trial-timeline")).to_have_attribute("data-drawn", "true", timeout=30_000)


def test_timeline_draws_and_zooming_requests_the_window(
    page: Page, demo_server: DemoServer
) -> None:
    trial_id = trial_of(demo_server.client("clinician"), "SIM-001", 0)
    open_trial(page, demo_server, trial_id)
    expect(hook(page, "trial-accuracy").locator("tbody tr")).to_have_count(6)
    expect(hook(page, "trial-accuracy").locator("tbody tr[data-transition='W-SD']")).to_be_visible()
    expect(hook(page, "trial-meta")).to_contain_text("SIM-001")
    expect(hook(page, "trial-missing")).to_have_text("none")
    expect(hook(page, "trial-subject-link")).to_have_attribute("href", "#/subjects/1")
    expect(hook(page, "trial-keys")).to_contain_text("next disagreement")

    # the next-disagreement key zooms to it: a windowed re-request
    with page.expect_request(lambda r: is_timeline(r, trial_id) and "t0=" in r.url) as jumped:
        page.keyboard.press("n")
    query = query_of(jumped.value)
    assert float(query["t0"]) < float(query["t1"])
    expect(hook(page, "trial-disagreement")).to_contain_text("1 of ")
    expect(hook(page, "trial-timeline")).not_to_have_attribute("data-window", "all")

    # zoom/pan (plotly_relayout) re-requests the window after a debounce, keeping the zoom
    plot = hook(page, "trial-timeline")
    with page.expect_request(lambda r: is_timeline(r, trial_id) and "t0=20" in r.url) as zoomed:
        plot.evaluate("el => Plotly.relayout(el, {'xaxis.range': [20, 30]})")
    query = query_of(zoomed.value)
    assert (float(query["t0"]), float(query["t1"])) == (20.0, 30.0)
    expect(plot).to_have_attribute("data-window", "20.00,30.00")
    shown = plot.evaluate("el => el.layout.xaxis4.range")
    assert shown == pytest.approx([20, 30])

    with page.expect_request(lambda r: is_timeline(r, trial_id) and "t0=" not in r.url):
        hook(page, "trial-whole").click()
    expect(plot).to_have_attribute("data-window", "all")


def test_label_corrections_are_sent_and_kept_in_the_history(
    page: Page, demo_server: DemoServer
) -> None:
    client = demo_server.client("clinician")
    email = demo_server.accounts["clinician"].email
    trial_id = trial_of(client, "SIM-001", 1)
    labels = client.get(f"/trials/{trial_id}/labels").json()
    label = labels[1]  # the first labelled change (walk → something)
    open_trial(page, demo_server, trial_id)

    hook(page, "trial-label-select").nth(1).click()
    expect(hook(page, "trial-selected")).to_contain_text(f"Label {label['id']}")
    expect(hook(page, "trial-history-entry")).to_have_count(1)
    # the list is drawn again: the focus stays on the label's button (issue 20 #8), not <body>
    expect(hook(page, "trial-label-select").nth(1)).to_be_focused()

    # nudge with the keyboard: one PATCH of the raw press time, then the history shows it
    with page.expect_request(
        lambda r: r.method == "PATCH" and r.url.endswith(f"/labels/{label['id']}")
    ) as nudged:
        page.keyboard.press("ArrowRight")
    assert nudged.value.post_data_json["t_s"] == pytest.approx(label["pressed_t_s"] + 0.05)
    expect(hook(page, "trial-history-entry")).to_have_count(2)
    latest = hook(page, "trial-history-entry").first
    expect(latest).to_contain_text(email)
    expect(latest).to_contain_text("+0.05 s")
    history = client.get(f"/labels/{label['id']}/history").json()
    assert [e["action"] for e in history] == ["created", "updated"]
    assert history[-1]["actor_email"] == email

    # re-label: the mode is stored and the evaluation is fetched again
    new_mode = next(m.value for m in MODES if m.value not in (label["mode"], "walk"))
    with page.expect_request(
        lambda r: r.method == "GET" and f"/trials/{trial_id}/evaluation" in r.url
    ):
        hook(page, "trial-label-mode").select_option(new_mode)
    expect(hook(page, "trial-history-entry")).to_have_count(3)
    after = {x["id"]: x for x in client.get(f"/trials/{trial_id}/labels").json()}
    assert after[label["id"]]["mode"] == new_mode
    assert len(client.get(f"/labels/{label['id']}/history").json()) >= 2

    # and back with the mode's key (W, S, A, D)
    key = {"walk": "w", "sit": "s", "stair_ascent": "a", "stair_descent": "d"}[label["mode"]]
    page.evaluate("document.activeElement && document.activeElement.blur()")
    with page.expect_request(lambda r: r.method == "PATCH") as keyed:
        page.keyboard.press(key)
    assert keyed.value.post_data_json == {"mode": label["mode"]}
    expect(hook(page, "trial-history-entry")).to_have_count(4)

    # drag the label's line on the plot: plotly reports the shape's new x (as a drag does)
    plot = hook(page, "trial-timeline")
    index = plot.evaluate(
        "(el, id) => el.layout.shapes.findIndex((s) => s.name === `label ${id}`)", label["id"]
    )
    assert index >= 0
    origin = plot.evaluate("el => el.layout.meta.time_origin_s")
    target = after[label["id"]]["corrected_t_s"] - origin - 0.2  # s from the first sample
    with page.expect_request(
        lambda r: r.method == "PATCH" and r.url.endswith(f"/labels/{label['id']}")
    ) as dragged:
        plot.evaluate(
            "(el, [k, x]) => Plotly.relayout(el, {[`shapes[${k}].x0`]: x, [`shapes[${k}].x1`]: x})",
            [index, target],
        )
    # corrected = raw − latency correction, so the raw time sent is the new x + correction
    expected_raw = origin + target + label["latency_correction_s"]
    assert dragged.value.post_data_json["t_s"] == pytest.approx(expected_raw, abs=1e-6)
    expect(hook(page, "trial-history-entry")).to_have_count(5)

    # add a label at the cursor, then delete it (two presses: the second confirms)
    hook(page, "trial-add-time").fill("3.5")
    hook(page, "trial-add-mode").select_option("sit")
    with page.expect_response(lambda r: r.request.method == "POST" and "/labels" in r.url) as made:
        hook(page, "trial-add").click()
    created = made.value.json()
    assert created["mode"] == "sit"
    assert created["latency_correction_s"] == 0
    expect(hook(page, "trial-selected")).to_contain_text(f"Label {created['id']}")
    hook(page, "trial-label-delete").click()
    with page.expect_request(lambda r: r.method == "DELETE"):
        hook(page, "trial-label-delete").click()
    expect(page.locator(f'tr[data-label-id="{created["id"]}"]')).to_have_count(0)

    hook(page, "trial-label-select").nth(1).click()
    expect(hook(page, "trial-history-entry")).to_have_count(5)
    expect(hook(page, "trial-accuracy")).to_be_visible()
    expect(plot).to_have_attribute("data-loading", "false")
    page.evaluate("window.scrollTo(0, 0)")
    screenshot(page, "trial-review", docs=True)


def test_evaluating_with_another_threshold_set(page: Page, demo_server: DemoServer) -> None:
    client = demo_server.client("clinician")
    subject = next(s for s in client.get("/subjects").json() if s["code"] == "SIM-004")
    sets = client.get(f"/subjects/{subject['id']}/threshold-sets").json()
    if not sets:  # the demo BO job proposes one; without it, propose one here
        made = client.post(
            f"/subjects/{subject['id']}/threshold-sets", json={"thresholds": {"W-SA": 45.0}}
        )
        assert made.status_code == 201, made.text
        sets = [made.json()]
    chosen = sets[0]
    trial_id = trial_of(client, "SIM-004", 0)
    open_trial(page, demo_server, trial_id)
    table = hook(page, "trial-accuracy")
    expect(table.locator("tbody tr")).to_have_count(6)
    expect(table).to_have_attribute("data-threshold-set", "table_i")

    with (
        page.expect_request(
            lambda r: (
                f"/trials/{trial_id}/evaluation" in r.url
                and f"threshold_set_id={chosen['id']}" in r.url
            )
        ),
        page.expect_request(
            lambda r: is_timeline(r, trial_id) and f"threshold_set_id={chosen['id']}" in r.url
        ),
    ):
        hook(page, "trial-threshold-set").select_option(str(chosen["id"]))
    expect(table).to_have_attribute("data-threshold-set", str(chosen["id"]))
    expect(table.locator("caption")).to_contain_text(f"threshold set v{chosen['version']}")
    expect(table.locator("tbody tr")).to_have_count(6)
    report = client.get(
        f"/trials/{trial_id}/evaluation", params={"threshold_set_id": chosen["id"]}
    ).json()
    overall = report["overall"]
    expect(hook(page, "trial-accuracy-overall")).to_contain_text(
        f"{overall['correct']} / {overall['total']}"
    )
    # What the subject feels with that set, as the API reports it.
    feel = hook(page, "trial-feel")
    switches = report["false_switches"]
    expect(feel.locator("tr[data-measure='false_switches'] td").nth(1)).to_have_text(
        f"{switches['count']} ({switches['per_min']:.2f} per minute)"
    )
    expect(feel.locator("tr[data-measure='wrong_mode'] td").nth(1)).to_contain_text(
        f"{report['wrong_mode']['s']:.2f} s"
    )


def long_trial_csv(minutes: float, sample_rate_hz: float = 500.0) -> bytes:
    """Simulated protocol trials one after another: a long recording as a compact trial file."""
    per_trial = 60.0
    cohort = simulate_cohort(
        1,
        seed=7,
        exo_model="ewalk",
        profile="typical",
        n_trials=int(minutes * 60 / per_trial) + 2,
        sample_rate_hz=sample_rate_hz,
    )
    parts = [t.trial for t in cohort[0][1]]
    n = int(minutes * 60 * sample_rate_hz)
    angle = np.concatenate([p.thigh_angle_deg for p in parts])[:n]
    grf = np.concatenate([p.grf for p in parts])[:n]
    mode = np.concatenate([p.mode for p in parts])[:n]
    assert len(angle) == n
    names = {m.code: m.value for m in MODES}
    out = io.StringIO()
    out.write(f"# exo_model: ewalk\n# sample_rate_hz: {sample_rate_hz:g}\n")
    out.write("time_s,thigh_angle_deg,grf,mode\n")
    time_s = np.arange(n) / sample_rate_hz
    rows = zip(time_s.tolist(), angle.tolist(), grf.tolist(), mode.tolist(), strict=True)
    for t, a, g, m in rows:
        out.write(f"{t:.3f},{a:.2f},{g:.0f},{names.get(m, '')}\n")
    return out.getvalue().encode()


def test_a_long_trial_is_drawn_from_a_bounded_figure(page: Page, demo_server: DemoServer) -> None:
    client = demo_server.client("clinician")
    subject = next(s for s in client.get("/subjects").json() if s["code"] == "SIM-003")
    visit = client.post("/sessions", json={"subject_id": subject["id"]}).json()
    body = long_trial_csv(10)  # 10 min at 500 Hz: 300 000 samples, just under the 8 MiB body limit
    assert len(body) < 8 * 1024 * 1024
    imported = client.post(
        f"/sessions/{visit['id']}/trials/import",
        files={"file": ("long.csv", body)},
        timeout=120,
    )
    assert imported.status_code == 201, imported.text
    trial_id = imported.json()["trials"][0]["id"]
    assert imported.json()["trials"][0]["sample_count"] == 300_000

    with page.expect_response(lambda r: is_timeline(r.request, trial_id), timeout=60_000) as first:
        open_trial(page, demo_server, trial_id)
    response = first.value
    limit = int(query_of(response.request)["max_points"])
    assert limit <= 4000
    assert "t0" not in query_of(response.request)
    figure = json.loads(response.body())
    assert figure["layout"]["meta"]["n_samples"] == 300_000
    for trace in figure["data"]:
        if trace["name"] in SIGNALS:
            assert 2 <= len(trace["x"]) <= limit
    assert len(response.body()) < 2_000_000  # bounded whatever the length of the recording

    plot = hook(page, "trial-timeline")
    with page.expect_response(
        lambda r: is_timeline(r.request, trial_id) and "t0=" in r.request.url, timeout=60_000
    ) as zoomed:
        plot.evaluate("el => Plotly.relayout(el, {'xaxis.range': [120, 130]})")
    window = json.loads(zoomed.value.body())
    assert window["layout"]["meta"]["step"] <= 2  # 5000 samples in 10 s: near full resolution
    expect(plot).to_have_attribute("data-window", "120.00,130.00", timeout=30_000)


def test_a_trial_without_samples_or_labels_says_what_to_do(
    page: Page, demo_server: DemoServer
) -> None:
    allow_console_errors(page, "409")  # the timeline and the evaluation answer 409 here
    client = demo_server.client("clinician")
    subject = next(s for s in client.get("/subjects").json() if s["code"] == "SIM-001")
    visit = client.post("/sessions", json={"subject_id": subject["id"]}).json()
    trial = client.post(f"/sessions/{visit['id']}/trials").json()
    login(page, demo_server, "clinician")
    page.goto(f"/#/trials/{trial['id']}")
    expect(page.locator("main")).to_have_attribute("data-ready", "trial")
    message = hook(page, "trial-timeline-message")
    expect(message).to_contain_text("no samples yet")
    expect(message.locator('a[href="#/live"]')).to_be_visible()
    expect(hook(page, "trial-labels")).to_contain_text("No labels yet")
    expect(hook(page, "trial-evaluation-error")).to_contain_text(
        f"Trial {trial['id']} has no samples yet to evaluate."
    )
    expect(hook(page, "trial-status")).to_have_text("recording")


def recorded_live_trial(demo_server: DemoServer, *, first_sample_after_s: float) -> int:
    """A stopped live trial on a new device whose first sample came some seconds after its start.

    Its samples and labels are stamped in server time (UNIX seconds), as a device streams them.
    """
    admin = demo_server.client("admin")
    device = admin.post("/devices", json={"serial": "EW-TIME", "exo_model": "ewalk"})
    assert device.status_code == 201, device.text
    clinician = demo_server.client("clinician")
    subject = clinician.post("/subjects", json={"code": "TIME-01", "exo_model": "ewalk"})
    assert subject.status_code == 201, subject.text
    visit = clinician.post(
        "/sessions", json={"subject_id": subject.json()["id"], "device_id": device.json()["id"]}
    )
    assert visit.status_code == 201, visit.text
    trial = clinician.post(f"/sessions/{visit.json()['id']}/trials").json()
    start = datetime.fromisoformat(trial["started_at"]).timestamp()
    simulated = simulate_cohort(1, seed=4, exo_model="ewalk", profile="typical", n_trials=1)[0][1][
        0
    ].trial
    shift = start + first_sample_after_s - float(simulated.time_s[0])
    rate = simulated.sample_rate_hz
    device_auth = {"Authorization": f"Bearer {device.json()['token']}"}
    edges = np.linspace(0, len(simulated), 9).astype(int)
    for seq, (a, b) in enumerate(zip(edges[:-1].tolist(), edges[1:].tolist(), strict=True)):
        body = {
            "t0": float(simulated.time_s[a]) + shift,
            "sample_rate_hz": rate,
            "thigh_angle_deg": simulated.thigh_angle_deg[a:b].tolist(),
            "grf": simulated.grf[a:b].tolist(),
        }
        put = httpx.put(
            f"{demo_server.url}/api/v1/device/trials/{trial['id']}/chunks/{seq}",
            json=body,
            headers=device_auth,
            timeout=30,
        )
        assert put.status_code == 201, put.text
    assert simulated.mode is not None
    previous = None
    for index in range(len(simulated)):
        code = int(simulated.mode[index])
        if code >= 0 and code != previous:
            posted = clinician.post(
                f"/trials/{trial['id']}/labels",
                json={
                    "t_s": float(simulated.time_s[index]) + shift,
                    "mode": Mode.from_code(code).value,
                    "client_id": f"time-{index}",
                },
            )
            assert posted.status_code == 201, posted.text
            previous = code
    clinician.post(f"/trials/{trial['id']}/stop").raise_for_status()
    return int(trial["id"])


def test_a_live_trial_reads_in_seconds_from_its_start(page: Page, demo_server: DemoServer) -> None:
    """Issue 20 #1 and #3: the Labelled transitions table of a live trial said epoch seconds,
    its Show buttons did nothing, and review counted from the first sample (not the start)."""
    after = 8.73
    trial_id = recorded_live_trial(demo_server, first_sample_after_s=after)
    client = demo_server.client("clinician")
    origin = client.get(f"/trials/{trial_id}").json()["time_origin_s"]
    report = client.get(f"/trials/{trial_id}/evaluation").json()
    first = report["trials"][0]["detections"][0]
    open_trial(page, demo_server, trial_id)
    table = hook(page, "trial-detection-table")
    expect(table.locator("tbody tr")).to_have_count(len(report["trials"][0]["detections"]))
    cell = table.locator("tbody tr").first.locator("td").nth(1)
    expect(cell).to_have_text(f"{first['gt_time_s'] - origin:.2f} s")
    assert float(cell.inner_text().removesuffix(" s")) < 600  # seconds into the trial, not epoch
    plot = hook(page, "trial-timeline")
    axis = plot.evaluate("el => el.layout.xaxis4.title.text")
    assert axis == "time since the trial started (s)"
    first_x = plot.evaluate("el => el.data.find((t) => t.name === 'θ angle').x[0]")
    assert first_x == pytest.approx(after, abs=0.01)  # the device streamed 8.73 s in
    with page.expect_request(lambda r: is_timeline(r, trial_id) and "t0=" in r.url) as shown:
        table.locator("tbody tr").first.get_by_role("button", name="Show").click()
    query = query_of(shown.value)
    at = first["gt_time_s"] - origin
    assert float(query["t0"]) == pytest.approx(max(0.0, at - 4), abs=0.01)
    assert float(query["t1"]) == pytest.approx(at + 4, abs=0.01)
    expect(plot).not_to_have_attribute("data-window", "all")
    screenshot(page, "review-live-trial-time", docs=True, element=hook(page, "trial-detections"))


def test_a_missed_transition_says_why_beside_another_set(
    page: Page, demo_server: DemoServer
) -> None:
    """Issue 20 "Why was this missed?": the explanation names the ICF value and the threshold."""
    client = demo_server.client("clinician")
    subject = next(s for s in client.get("/subjects").json() if s["code"] == "SIM-001")
    made = client.post(  # the top of Ω: no stair ascent is detected with it
        f"/subjects/{subject['id']}/threshold-sets", json={"thresholds": {"W-SA": 65.0}}
    )
    assert made.status_code == 201, made.text
    proposal = made.json()
    # the demo's first recorded trial of SIM-001 (an earlier test may open a newer, empty one);
    # Table I detects its six transitions
    visits = [v for v in client.get("/sessions").json() if v["subject_code"] == "SIM-001"]
    trial_id = min(
        int(t["id"])
        for v in visits
        for t in client.get(f"/sessions/{v['id']}").json()["trials"]
        if client.get(f"/trials/{t['id']}").json()["sample_count"] > 0
    )
    timeline = client.get(
        f"/plots/trials/{trial_id}/timeline",
        params={"threshold_set_id": proposal["id"], "compare_table_i": "true"},
    )
    assert timeline.status_code == 200, timeline.text
    meta = timeline.json()["layout"]["meta"]
    missed = next(e for e in meta["explanations"] if e["transition"] == "W-SA")
    assert missed["outcome"] == "missed", missed
    decision = missed["decisions"][0]
    assert decision["threshold"] == 65.0
    open_trial(page, demo_server, trial_id)

    with page.expect_request(
        lambda r: is_timeline(r, trial_id) and f"threshold_set_id={proposal['id']}" in r.url
    ):
        hook(page, "trial-threshold-set").select_option(str(proposal["id"]))
    row = hook(page, "trial-why-table").locator(
        f"tbody tr[data-transition='W-SA'][data-t='{missed['t']:.2f}']"
    )
    expect(row).to_have_attribute("data-outcome", "missed")
    shown = row.locator("[data-hook='trial-why-text']")
    expect(shown).to_have_count(1)
    expect(shown).to_contain_text("missed")  # the outcome in words, not colour alone
    expect(shown).to_contain_text(f"ICF-1 = {decision['value']:.1f}° < W-SA 65.00°")
    expect(shown).to_contain_text(missed["text"])
    # the Labelled transitions table says why too
    detections = hook(page, "trial-detection-table")
    expect(detections.locator("[data-hook='trial-detection-why']").first).to_contain_text("< W-SA")

    # beside the Table I defaults: a second column, where the same transition is detected
    with page.expect_request(lambda r: is_timeline(r, trial_id) and "compare_table_i" in r.url):
        hook(page, "trial-compare-set").select_option("table_i")
    expect(row.locator("[data-hook='trial-why-text']")).to_have_count(2)
    other = row.locator("[data-hook='trial-why-text']").nth(1)
    expect(other).to_have_attribute("data-outcome", "detected")
    expect(other).to_contain_text("> W-SA 50.52°")
    headers = hook(page, "trial-why-table").locator("thead th")
    expect(headers.nth(2)).to_contain_text(f"threshold set v{proposal['version']}")
    expect(headers.nth(3)).to_contain_text("Table I defaults")
    # its time button shows it on the timeline; the panel stays (and the focus on the button)
    with page.expect_request(lambda r: is_timeline(r, trial_id) and "t0=" in r.url):
        row.get_by_role("button").click()
    plot = hook(page, "trial-timeline")
    expect(plot).not_to_have_attribute("data-window", "all")
    expect(plot).to_have_attribute("data-loading", "false")
    expect(row.get_by_role("button")).to_be_focused()
    # the thresholds in force are drawn on θ at each judged MHF, for both sets
    names = plot.evaluate("el => el.data.map((t) => t.name)")
    assert "threshold on θ angle (Table I defaults)" in names
    assert any(n.startswith("threshold on θ angle (threshold set v") for n in names)
    screenshot(page, "review-why-missed", element=hook(page, "trial-explanations"), docs=True)
