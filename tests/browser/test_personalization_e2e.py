"""Issue 19, seen working end to end: tuning during the session, proven live, then signed.

A clinician puts the device on a new subject and starts a personalization run on the live
page. The device simulator streams; an observer, in another browser, starts each trial,
labels every mode change with the keyboard, stops it and says its labels are done. After
trial 2 the run has a candidate; during trial 3 (which the clinician's page joins) the live
plot of both pages draws the candidate's mode
(replayed in shadow on the server) under the device's own, and the scoreboard compares it
with the approved set on trial 3, which it did not train on. The clinician signs the
candidate on the run page (the approval dialog shows the live proof), and the run ends.
Everything is real: `exotune serve --demo`, `exotune device simulate`, the Debian chromium.
"""

from __future__ import annotations

import time
from typing import Any

import httpx
from playwright.sync_api import Browser, Page, expect

from .conftest import DemoServer, allow_console_errors, login, screenshot

CODE = "LAB-P19-01"
DEVICE = "EXO-DEMO-1"
PAIR = "W-SA/SA-W"
KEYS = {"Walk": "w", "Sit": "s", "Stair ascent": "a", "Stair descent": "d"}
ROWS = '[data-hook="live-label"]'
LABELS_PER_TRIAL = 6  # mode changes labelled per trial: a cycle of the simulated walk
JOB_TIMEOUT_S = 300.0


def hook(page: Page, name: str) -> Any:
    return page.locator(f'[data-hook="{name}"]')


def device_mode(page: Page) -> str | None:
    chip = hook(page, "live-device-mode").locator(".mode")
    return chip.inner_text().strip() if chip.count() else None


def label_mode_changes(page: Page, count: int, timeout_s: float = 150.0) -> None:
    """Press the key of the device's mode each time it changes, ``count`` times."""
    deadline = time.monotonic() + timeout_s
    previous = device_mode(page)
    pressed = 0
    while pressed < count:
        assert time.monotonic() < deadline, f"only {pressed} mode changes in {timeout_s} s"
        current = device_mode(page)
        if current and previous and current != previous:
            rows = page.locator(ROWS).count()
            page.keyboard.press(KEYS[current])
            expect(page.locator(ROWS)).to_have_count(rows + 1)
            pressed += 1
        previous = current or previous
        page.wait_for_timeout(50)


def new_subject_on_the_device(client: httpx.Client) -> tuple[int, int]:
    """A new subject, in an open session on the demo device (the demo's session ended)."""
    created = client.post("/subjects", json={"code": CODE, "exo_model": "ewalk"})
    assert created.status_code == 201, created.text
    device = next(d for d in client.get("/devices").json() if d["serial"] == DEVICE)
    for visit in client.get("/sessions", params={"device_id": device["id"], "open": True}).json():
        client.post(f"/sessions/{visit['id']}/end").raise_for_status()
    opened = client.post(
        "/sessions", json={"subject_id": created.json()["id"], "device_id": device["id"]}
    )
    assert opened.status_code == 201, opened.text
    return created.json()["id"], device["id"]


def record_a_labelled_trial(observer: Page, *, done: bool) -> int:
    """The observer starts a trial, labels its mode changes, stops it (and says labels done)."""
    hook(observer, "live-start").click()
    expect(hook(observer, "live-trial")).to_have_attribute("data-status", "recording")
    trial_id = int(hook(observer, "live-trial").get_attribute("data-trial-id"))
    observer.wait_for_function(
        "() => window.exotuneLive && window.exotuneLive.lastDrawnSeq > 3", timeout=60_000
    )
    label_mode_changes(observer, LABELS_PER_TRIAL)
    expect(observer.locator(f'{ROWS}[data-state="saved"]')).to_have_count(LABELS_PER_TRIAL)
    if done:
        stop_and_say_done(observer, trial_id)
    return trial_id


def stop_and_say_done(observer: Page, trial_id: int) -> None:
    hook(observer, "live-stop").click()
    expect(hook(observer, "live-trial")).to_have_attribute("data-status", "stopped")
    button = hook(observer, "live-labels-done")
    expect(button).to_have_attribute("data-trial-id", str(trial_id))
    button.click()
    expect(hook(observer, "live-labels-done-at")).to_have_attribute("data-trial-id", str(trial_id))


def wait_for_candidate(client: httpx.Client, run_id: int, steps: int) -> dict[str, Any]:
    """The run once its step ``steps`` has finished and it has a candidate."""
    deadline = time.monotonic() + JOB_TIMEOUT_S
    while True:
        run: dict[str, Any] = client.get(f"/personalization-runs/{run_id}").json()
        finished = [s for s in run["steps"] if s["job_status"] in ("succeeded", "failed")]
        if len(finished) >= steps and run["candidate"] is not None:
            return run
        assert time.monotonic() < deadline, f"no candidate after step {steps}: {run}"
        time.sleep(0.5)


def test_a_run_proposes_during_the_session_proves_it_live_and_the_clinician_signs(
    page: Page, browser: Browser, demo_server: DemoServer, simulator: Any
) -> None:
    allow_console_errors(page, "409")
    client = demo_server.client("clinician")
    subject_id, device_id = new_subject_on_the_device(client)

    # The clinician starts the run on the live page: one pair, BO, 8 new evaluations a step.
    login(page, demo_server, "clinician")
    page.goto(f"/#/live?subject={subject_id}&device={device_id}")
    expect(page.locator('main[data-ready="live"]')).to_be_visible()
    expect(hook(page, "live-run-form")).to_be_visible()  # (.all() below does not wait)
    for box in hook(page, "live-run-pair").all():
        if box.get_attribute("data-pair") != PAIR:
            box.uncheck()
    hook(page, "live-run-step-iterations").fill("8")
    hook(page, "live-run-quiet").fill("3600")  # the observer says when labels are done
    hook(page, "live-run-start").click()
    expect(hook(page, "live-run")).to_have_attribute("data-status", "active")
    run_id = int(hook(page, "live-run").get_attribute("data-run-id"))
    assert client.get(f"/personalization-runs/{run_id}").json()["pairs"] == [PAIR]

    observer_context = browser.new_context(
        viewport={"width": 1366, "height": 900}, base_url=demo_server.url
    )
    try:
        observer = observer_context.new_page()
        login(observer, demo_server, "observer")
        observer.goto(f"/#/live?subject={subject_id}&device={device_id}")
        expect(observer.locator('main[data-ready="live"]')).to_be_visible()
        expect(hook(observer, "live-run")).to_have_attribute("data-run-id", str(run_id))
        simulator(device_id, DEVICE)

        # Trials 1 and 2: streamed, labelled, done; the run steps after each.
        first = record_a_labelled_trial(observer, done=True)
        second = record_a_labelled_trial(observer, done=True)
        run = wait_for_candidate(client, run_id, steps=2)
        assert [s["trial_ids"] for s in run["steps"]][:2] == [[first], [first, second]]
        candidate = run["candidate"]
        expect(hook(page, "live-run-candidate")).to_have_attribute(
            "data-set-id", str(candidate["set_id"])
        )
        steps = page.locator('[data-hook="live-run-steps"] tbody tr')
        expect(steps).to_have_count(len(run["steps"]))

        # Trial 3: the candidate's band under the device's, and the scoreboard on trial 3.
        hook(observer, "live-start").click()
        expect(hook(observer, "live-trial")).to_have_attribute("data-status", "recording")
        third = int(hook(observer, "live-trial").get_attribute("data-trial-id"))
        # The clinician's page joins the trial the observer started (the page offers it).
        hook(page, "live-start").click()
        expect(hook(page, "live-running")).to_be_visible()
        hook(page, "live-resume").click()
        expect(hook(page, "live-trial")).to_have_attribute("data-trial-id", str(third))
        plot = hook(page, "live-plot")
        for viewer in (page, observer):
            expect(hook(viewer, "live-plot")).to_have_attribute(
                "data-candidate-step", str(candidate["step"]), timeout=60_000
            )
            expect(hook(viewer, "live-candidate-now")).to_be_visible()
        assert plot.get_attribute("data-candidate-set-id") == str(candidate["set_id"])
        label_mode_changes(observer, LABELS_PER_TRIAL)
        unseen = page.locator(
            f'[data-hook="live-scoreboard"][data-candidate-set-id="{candidate["set_id"]}"]'
            ' [data-hook="live-scoreboard-unseen"] tbody tr'
        )
        expect(unseen).to_have_count(2, timeout=60_000)  # approved and candidate on trial 3
        board = client.get(f"/personalization-runs/{run_id}/scoreboard").json()
        assert third in board["unseen"]["trial_ids"]
        assert first not in board["unseen"]["trial_ids"]
        for role in ("approved", "candidate"):
            row = page.locator(f'[data-hook="live-scoreboard-unseen"] tr[data-role="{role}"]')
            expect(row).to_have_attribute(
                "data-detected", str(board["unseen"][role]["detected"]), timeout=30_000
            )
        per_trial = '[data-hook="live-scoreboard-trials"] tbody tr'
        current = page.locator(
            f'{per_trial}[data-role="candidate"][data-set-id="{candidate["set_id"]}"]'
        )
        expect(current.and_(page.locator(f'[data-trial-id="{third}"]'))).to_have_attribute(
            "data-trained-on", "false"
        )
        expect(current.and_(page.locator(f'[data-trial-id="{first}"]'))).to_have_attribute(
            "data-trained-on", "true"
        )
        expect(hook(page, "live-scoreboard-verdict")).to_have_attribute(
            "data-ready", "true" if board["ready_to_sign"] else "false"
        )
        screenshot(page, "personalization-live-candidate", docs=True)
        screenshot(observer, "personalization-live-observer")
        hook(observer, "live-stop").click()  # no "labels done": the candidate stays step 2's
        expect(hook(observer, "live-trial")).to_have_attribute("data-status", "stopped")
    finally:
        observer_context.close()

    # The clinician signs the candidate on the run page, with the live proof in the dialog.
    page.goto(f"/#/runs/{run_id}")
    expect(page.locator('main[data-ready="run"]')).to_be_visible()
    expect(hook(page, "run-candidate")).to_have_attribute("data-set-id", str(candidate["set_id"]))
    expect(hook(page, "run-convergence")).to_have_attribute("data-drawn", "true")
    expect(page.locator('[data-hook="run-steps"] tbody tr')).to_have_count(len(run["steps"]))
    # What the run started from is shown with its values (the approved set, else Table I).
    shown = client.get(f"/personalization-runs/{run_id}").json()
    for transition, value in shown["started_from"]["thresholds"].items():
        start_cell = page.locator(
            f'[data-hook="run-candidates"] tr[data-transition="{transition}"] td'
        ).nth(1)  # after the transition's name
        expect(start_cell).to_have_text(f"{value:.2f}")
    screenshot(page, "personalization-run-page", docs=True)
    hook(page, "run-approve").click()
    dialog = hook(page, "approve-dialog")
    expect(dialog).to_be_visible()
    expect(hook(page, "approve-live-section")).to_have_attribute("data-current", "true")
    expect(hook(page, "approve-live-verdict")).to_have_attribute(
        "data-ready", "true" if board["ready_to_sign"] else "false"
    )
    screenshot(page, "personalization-approve-dialog", docs=True, full_page=False)
    hook(page, "approve-password").fill(demo_server.accounts["clinician"].password)
    for box in hook(page, "approve-despite-check").all():
        box.check()
    hook(page, "approve-submit").click()
    expect(hook(page, "run-page")).to_have_attribute("data-run-status", "ended")
    expect(hook(page, "run-status")).to_have_text("ended: approved")
    sets = client.get(f"/subjects/{subject_id}/threshold-sets").json()
    signed = next(s for s in sets if s["id"] == candidate["set_id"])
    assert signed["status"] == "approved"
    assert signed["personalization"] == {"run_id": run_id, "step": candidate["step"]}
    ended = client.get(f"/personalization-runs/{run_id}").json()
    assert (ended["status"], ended["end_reason"]) == ("ended", "approved")
