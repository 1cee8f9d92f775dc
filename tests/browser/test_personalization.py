"""The live page's personalization panel (issue 19) against a real demo server.

A clinician starts a run on the device's open session (pairs, method, budget, step size, quiet
seconds as typed), an observer on another browser sees the same run read-only (no form, no
Stop), the clinician stops it and may start another; an observer stops a trial and says its
labels are done (``POST /trials/{id}/labels-done``), which the page and the server then show.
With exploration trials off (the default), the panel offers none and asks the server nothing
of them (tests/browser/test_exploration.py has them on).
"""

from __future__ import annotations

import re
from typing import Any

from playwright.sync_api import Browser, Page, Request, expect

from exotune.core.sim import simulate_cohort
from exotune.core.trialio import format_trial
from exotune.server.demo import DEMO_EXO, DEMO_SEED, DEMO_SUBJECTS

from .conftest import DemoServer, allow_console_errors, login, screenshot

DEVICE = "EXO-DEMO-1"
SUBJECT = "SIM-003"  # its demo session ended: the tests open one on the free demo device
STEP_1_TUNING = (
    r"Step 1 is tuning on \d+ labelled trial\(s\) \(tuning job \d+, (queued|running)\)\."
)
# Before step 1 is queued, while the demo's stopped trials are not yet quiet for the run's 12.5 s.
WAITING_FOR_QUIET = re.escape(
    "A stopped trial with labels: mark its labels done, or leave them unchanged for 12.5 s "
    "after the stop, and the next step starts."
)


def hook(page: Page, name: str) -> Any:
    return page.locator(f'[data-hook="{name}"]')


def demo_session(demo_server: DemoServer) -> tuple[int, int, int]:
    """(subject id, device id, session id) of the subject's open session on the device.

    The demo ended the subject's session and left the device free: the first call opens a
    session of the subject on the device (as a clinician; only a clinician binds a device)
    with the five labelled trials the demo seeded for it, later calls find that session."""
    with demo_server.client("clinician") as client:
        subject = next(s for s in client.get("/subjects").json() if s["code"] == SUBJECT)
        device = next(d for d in client.get("/devices").json() if d["serial"] == DEVICE)
        sessions = client.get("/sessions", params={"device_id": device["id"], "open": True})
        session = next((s for s in sessions.json() if s["subject_id"] == subject["id"]), None)
        if session is None:
            body = {"subject_id": subject["id"], "device_id": device["id"]}
            opened = client.post("/sessions", json=body)
            assert opened.status_code == 201, opened.text
            session = opened.json()
            cohort = simulate_cohort(
                DEMO_SUBJECTS, seed=DEMO_SEED, exo_model=DEMO_EXO, profile="mixed"
            )
            params, sims = next(c for c in cohort if c[0].code == SUBJECT)
            for number, sim in enumerate(sims, start=1):
                name = f"{params.code}-trial{number}.csv"
                files = {"file": (name, format_trial(sim.trial), "text/csv")}
                imported = client.post(f"/sessions/{session['id']}/trials/import", files=files)
                assert imported.status_code == 201, imported.text
    return subject["id"], device["id"], session["id"]


def open_live(page: Page, subject_id: int, device_id: int) -> None:
    page.goto(f"/#/live?subject={subject_id}&device={device_id}")
    expect(page.locator('main[data-ready="live"]')).to_be_visible()


def test_a_clinician_starts_and_stops_a_run_that_an_observer_follows_read_only(
    page: Page, browser: Browser, demo_server: DemoServer
) -> None:
    client = demo_server.client("clinician")
    subject_id, device_id, session_id = demo_session(demo_server)
    assert client.get(f"/sessions/{session_id}/personalization-runs").json() == []

    login(page, demo_server, "clinician")
    open_live(page, subject_id, device_id)
    panel = hook(page, "live-run")
    expect(panel).to_have_attribute("data-status", "none")
    # The defaults: all three pairs, BO, 30 per pair, 10 per step, 20 s.
    boxes = hook(page, "live-run-pair")
    expect(boxes).to_have_count(3)
    for k in range(3):
        expect(boxes.nth(k)).to_be_checked()
    expect(hook(page, "live-run-method")).to_have_value("bo")
    expect(hook(page, "live-run-budget")).to_have_value("30")
    expect(hook(page, "live-run-step-iterations")).to_have_value("10")
    expect(hook(page, "live-run-quiet")).to_have_value("20")

    # No pair: the page says so and sends nothing.
    for k in range(3):
        boxes.nth(k).uncheck()
    hook(page, "live-run-start").click()
    expect(hook(page, "live-run-error")).to_have_text("Choose at least one pair to tune.")
    assert client.get(f"/sessions/{session_id}/personalization-runs").json() == []

    page.locator('[data-hook="live-run-pair"][data-pair="W-SA/SA-W"]').check()
    page.locator('[data-hook="live-run-pair"][data-pair="W-SD/SD-W"]').check()
    hook(page, "live-run-budget").fill("24")
    hook(page, "live-run-step-iterations").fill("8")
    hook(page, "live-run-quiet").fill("12.5")
    hook(page, "live-run-start").click()
    expect(panel).to_have_attribute("data-status", "active")
    run_id = int(panel.get_attribute("data-run-id"))
    run = client.get(f"/personalization-runs/{run_id}").json()
    assert run["session_id"] == session_id
    assert run["pairs"] == ["W-SA/SA-W", "W-SD/SD-W"]
    assert (run["method"], run["budget_per_pair"], run["step_iterations"]) == ("bo", 24, 8)
    assert run["quiet_s"] == 12.5
    assert run["created_by_email"] == demo_server.accounts["clinician"].email
    # Its first step may be queued or already running by the time the page shows it, or not
    # yet queued when the demo's trials stopped less than the quiet time ago; the page may also
    # show the state of its last poll, before the one the API answered just now.
    waiting = re.escape(run["waiting_for"]).replace(r"queued", "(queued|running)")
    either = re.compile(f"^({waiting}|{STEP_1_TUNING}|{WAITING_FOR_QUIET})$")
    expect(hook(page, "live-run-waiting")).to_have_text(either)
    expect(hook(page, "live-run-evaluations")).to_have_text(
        "Evaluations: W-SA/SA-W 0 of 24 · W-SD/SD-W 0 of 24"
    )
    expect(hook(page, "live-run-form")).to_have_count(0)  # one active run per session
    expect(hook(page, "live-run-link")).to_have_attribute("href", f"#/runs/{run_id}")
    screenshot(page, "personalization-run-started")

    # An observer, in another browser, sees the same run and cannot start or stop one.
    observer_context = browser.new_context(
        viewport={"width": 1366, "height": 900}, base_url=demo_server.url
    )
    try:
        observer = observer_context.new_page()
        login(observer, demo_server, "observer")
        open_live(observer, subject_id, device_id)
        expect(hook(observer, "live-run")).to_have_attribute("data-run-id", str(run_id))
        # The demo's trials may become quiet (12.5 s after their stop) since: step 1 then runs.
        expect(hook(observer, "live-run-waiting")).to_have_text(either)
        expect(hook(observer, "live-run-stop")).to_have_count(0)
        expect(hook(observer, "live-run-form")).to_have_count(0)

        # The clinician stops it; the observer's page follows by its polling.
        hook(page, "live-run-stop").click()
        expect(panel).to_have_attribute("data-status", "ended")
        expect(hook(page, "live-run-status")).to_have_text("ended: stopped")
        stopped = client.get(f"/personalization-runs/{run_id}").json()
        assert (stopped["status"], stopped["end_reason"]) == ("ended", "stopped")
        expect(hook(observer, "live-run")).to_have_attribute("data-status", "ended")
        expect(hook(observer, "live-run-observer")).to_have_text(
            "A clinician can start another run."
        )
        expect(hook(observer, "live-run-form")).to_have_count(0)
    finally:
        observer_context.close()

    # A stopped run can be followed by another; stopping it twice is refused by the server.
    expect(hook(page, "live-run-form")).to_be_visible()
    again = client.post(f"/personalization-runs/{run_id}/stop")
    assert again.status_code == 409


def test_an_observer_says_a_stopped_trials_labels_are_done(
    page: Page, demo_server: DemoServer
) -> None:
    allow_console_errors(page, "409")  # none expected; a refused repeat would say 409
    client = demo_server.client("observer")
    subject_id, device_id, _session_id = demo_session(demo_server)
    login(page, demo_server, "observer")
    open_live(page, subject_id, device_id)
    expect(hook(page, "live-labels-done")).to_have_count(0)  # no trial on the page yet

    # The device's open session is the subject's: an observer may start a trial in it.
    hook(page, "live-start").click()
    expect(hook(page, "live-trial")).to_have_attribute("data-status", "recording")
    trial_id = int(hook(page, "live-trial").get_attribute("data-trial-id"))
    expect(hook(page, "live-labels-done")).to_have_count(0)  # not while it records
    refused = client.post(f"/trials/{trial_id}/labels-done")
    assert refused.status_code == 409  # the server refuses it too while recording

    hook(page, "live-stop").click()
    expect(hook(page, "live-trial")).to_have_attribute("data-status", "stopped")
    button = hook(page, "live-labels-done")
    expect(button).to_have_attribute("data-trial-id", str(trial_id))
    assert client.get(f"/trials/{trial_id}").json()["labels_done_at"] is None
    button.click()
    done = hook(page, "live-labels-done-at")
    expect(done).to_have_attribute("data-trial-id", str(trial_id))
    expect(hook(page, "live-labels-done")).to_have_count(0)
    stamped = client.get(f"/trials/{trial_id}").json()["labels_done_at"]
    assert stamped is not None
    number = client.get(f"/trials/{trial_id}").json()["number"]
    expect(done).to_contain_text(f"Labels of trial {number} done")
    screenshot(page, "personalization-labels-done")


def test_with_exploration_trials_off_the_panel_shows_none(
    page: Page, demo_server: DemoServer
) -> None:
    client = demo_server.client("clinician")
    assert client.get("/auth/me").json()["exploration_trials"] is False
    # SIM-004's open session holds the demo's finished run, whose candidate could be explored.
    subject = next(s for s in client.get("/subjects").json() if s["code"] == "SIM-004")
    visit = next(
        s for s in client.get("/sessions", params={"open": True}).json()
        if s["subject_id"] == subject["id"]
    )  # fmt: skip
    asked: list[str] = []

    def note(request: Request) -> None:
        if re.search(r"/exploration-grants|/threshold-sets/\d+/explore", request.url):
            asked.append(request.url)

    page.on("request", note)
    login(page, demo_server, "clinician")
    open_live(page, subject["id"], visit["device_id"])
    expect(hook(page, "live-run-candidate")).to_be_visible()
    expect(hook(page, "live-run-steps")).to_be_visible()
    expect(hook(page, "live-explore")).to_be_hidden()
    expect(hook(page, "live-explore-sign")).to_have_count(0)
    expect(hook(page, "live-explore-grants")).to_have_count(0)
    expect(hook(page, "live-explore-banner")).to_be_empty()
    page.wait_for_timeout(1000)  # (a request the panel would have sent has been seen by now)
    assert asked == []
