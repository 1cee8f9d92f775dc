"""One session in the gait lab, end to end, through the dashboard in Chromium.

A clinician creates a subject, brings in two earlier recordings (imported, as a researcher
would), starts a trial on an exoskeleton while the device simulator streams, labels every
transition with the keyboard as the device's mode changes, reloads mid-trial and loses no
label, stops, reviews the trial, runs a BO job and watches its progress, approves the
proposal with the password, and sees the device apply the new version on the Devices page.
Everything runs for real: `exotune serve --demo`, `exotune device simulate`, the Debian
chromium.
"""

from __future__ import annotations

import time
from typing import Any

from playwright.sync_api import Page, expect

from exotune.core.sim import simulate_cohort
from exotune.core.trialio import format_trial

from .conftest import (
    BusyJobQueue,
    DemoServer,
    allow_console_errors,
    login,
    screenshot,
    watch_job,
)

CODE = "LAB-E2E-01"
DEVICE = "EXO-DEMO-1"
PAIR = "W-SA/SA-W"
KEYS = {"Walk": "w", "Sit": "s", "Stair ascent": "a", "Stair descent": "d"}
SHORT = {"Walk": "W", "Sit": "S", "Stair ascent": "SA", "Stair descent": "SD"}
TRANSITIONS = {"W-S", "S-W", "W-SA", "SA-W", "W-SD", "SD-W"}
ROWS = '[data-hook="live-label"]'


def hook(page: Page, name: str) -> Any:
    return page.locator(f'[data-hook="{name}"]')


def import_recordings(demo_server: DemoServer, subject_id: int) -> None:
    """Two earlier trials of the subject (simulated outlier recordings), imported by file."""
    cohort = simulate_cohort(1, seed=11, exo_model="ewalk", profile="outlier", n_trials=2)
    with demo_server.client("clinician") as client:
        visit = client.post("/sessions", json={"subject_id": subject_id})
        visit.raise_for_status()
        for number, simulated in enumerate(cohort[0][1], start=1):
            trial = simulated.trial
            text = format_trial(
                type(trial)(
                    time_s=trial.time_s,
                    thigh_angle_deg=trial.thigh_angle_deg,
                    grf=trial.grf,
                    mode=trial.mode,
                    metadata=dict(trial.metadata) | {"subject": CODE},
                )
            )
            files = {"file": (f"{CODE}-recording{number}.csv", text, "text/csv")}
            response = client.post(f"/sessions/{visit.json()['id']}/trials/import", files=files)
            assert response.status_code == 201, response.text
        ended = client.post(f"/sessions/{visit.json()['id']}/end")
        ended.raise_for_status()


def device_mode(page: Page) -> str | None:
    chip = hook(page, "live-device-mode").locator(".mode")
    return chip.inner_text().strip() if chip.count() else None


def label_transitions(page: Page, seen: set[str], *, until: int, timeout_s: float) -> None:
    """Press the mode key whenever the device's own mode changes, until ``until`` labels."""
    deadline = time.monotonic() + timeout_s
    previous = device_mode(page)
    while page.locator(ROWS).count() < until:
        assert time.monotonic() < deadline, f"only saw the transitions {sorted(seen)}"
        current = device_mode(page)
        if current and previous and current != previous:
            count = page.locator(ROWS).count()
            page.keyboard.press(KEYS[current])
            expect(page.locator(ROWS)).to_have_count(count + 1)
            seen.add(f"{SHORT[previous]}-{SHORT[current]}")
        previous = current or previous
        page.wait_for_timeout(50)


def test_a_lab_session_from_a_new_subject_to_the_device_applying_its_thresholds(
    page: Page, demo_server: DemoServer, simulator: Any
) -> None:
    allow_console_errors(page, "409")  # the device's open demo session, ended on the page
    login(page, demo_server, "clinician")

    # A new subject, pseudonymous code only.
    page.goto("/#/subjects")
    expect(page.locator('main[data-ready="subjects"]')).to_be_visible()
    hook(page, "subjects-create-code").fill(CODE)
    hook(page, "subjects-create-model").select_option("ewalk")
    hook(page, "subjects-create-submit").click()
    expect(hook(page, "subjects-created")).to_contain_text(CODE)
    with demo_server.client("clinician") as client:
        subject = next(s for s in client.get("/subjects").json() if s["code"] == CODE)
        device = next(d for d in client.get("/devices").json() if d["serial"] == DEVICE)
    import_recordings(demo_server, subject["id"])

    # The live session: the demo left this device free, so the trial starts at once (a
    # session of the subject opens on the device; no one else's has to end).
    hook(page, "subjects-start-live").click()
    expect(page.locator('main[data-ready="live"]')).to_be_visible()
    expect(hook(page, "live-subject")).to_have_value(str(subject["id"]))
    hook(page, "live-device").select_option(str(device["id"]))
    hook(page, "live-start").click()
    expect(hook(page, "live-trial")).to_have_attribute("data-status", "recording")
    expect(hook(page, "live-conflict")).to_have_count(0)
    trial_id = int(hook(page, "live-trial").get_attribute("data-trial-id"))

    simulator(device["id"], DEVICE)
    page.wait_for_function(
        "() => window.exotuneLive && window.exotuneLive.lastDrawnSeq > 5", timeout=30_000
    )
    expect(hook(page, "live-device-mode").locator(".mode")).to_be_visible()

    # Label what the device's mode shows; reload after three labels; then the rest.
    seen: set[str] = set()
    label_transitions(page, seen, until=3, timeout_s=60)
    before_reload = page.locator(ROWS).evaluate_all(
        "rows => rows.map(r => [r.dataset.clientId, r.dataset.mode])"
    )
    page.reload()
    expect(page.locator('main[data-ready="live"]')).to_be_visible()
    expect(hook(page, "live-trial")).to_have_attribute("data-trial-id", str(trial_id))
    expect(page.locator(ROWS)).to_have_count(3)
    after_reload = page.locator(ROWS).evaluate_all(
        "rows => rows.map(r => [r.dataset.clientId, r.dataset.mode])"
    )
    assert after_reload == before_reload
    page.wait_for_function(
        "() => window.exotuneLive && window.exotuneLive.lastDrawnSeq > 0", timeout=30_000
    )
    expect(hook(page, "live-device-mode").locator(".mode")).to_be_visible()
    label_transitions(page, seen, until=8, timeout_s=110)
    assert seen == TRANSITIONS, f"labelled {sorted(seen)}"
    screenshot(page, "e2e-live-labelled")

    with demo_server.client("clinician") as client:
        stored = client.get(f"/trials/{trial_id}/labels").json()
    pressed = page.locator(ROWS).evaluate_all("rows => rows.map(r => r.dataset.clientId)")
    assert sorted(x["client_id"] for x in stored) == sorted(pressed)  # each once, none lost

    # Stop and review.
    hook(page, "live-stop").click()
    hook(page, "live-review-link").first.click()
    expect(page.locator('main[data-ready="trial"]')).to_be_visible()
    expect(hook(page, "trial-timeline")).to_have_attribute("data-drawn", "true", timeout=30_000)
    expect(hook(page, "trial-accuracy")).to_be_visible()

    # Tune the stair-ascent pair with BO and watch the progress arrive.
    page.goto(f"/#/subjects/{subject['id']}")
    expect(page.locator('main[data-ready="subject"]')).to_be_visible()
    expect(hook(page, "subject-trial-row")).to_have_count(3)
    hook(page, "tune-method-bo").check()
    hook(page, "tune-pair").select_option(PAIR)
    hook(page, "tune-iterations").fill("12")
    # Another subject's job holds the one job slot: this one waits queued, its page follows it.
    with demo_server.client("clinician") as client:
        other = next(s for s in client.get("/subjects").json() if s["id"] != subject["id"])
    with BusyJobQueue(demo_server, other["id"]):  # cancelled when the block ends
        watch = watch_job(page)
        hook(page, "tune-run").click()
        expect(page.locator('main[data-ready="job"]')).to_be_visible()
        expect(hook(page, "job-status")).to_have_text("queued")
    deadline = time.monotonic() + 180
    while hook(page, "job-page").get_attribute("data-job-status") not in ("succeeded", "failed"):
        assert time.monotonic() < deadline, "the BO job did not finish"
        page.wait_for_timeout(100)
    expect(hook(page, "job-page")).to_have_attribute("data-job-status", "succeeded")
    assert watch.statuses[0] == "queued", watch  # the page followed it without a reload
    assert watch.statuses[-1] == "succeeded", watch
    assert watch.progress[-1] == "12", watch
    expect(hook(page, "job-surrogate-plot")).to_have_attribute("data-drawn", "true")

    # Approve with the password and a meaning.
    hook(page, "job-approve").click()
    hook(page, "approve-password").fill(demo_server.accounts["clinician"].password)
    hook(page, "approve-meaning").select_option("approved for use")
    hook(page, "approve-submit").click()
    expect(hook(page, "job-set")).to_have_attribute("data-status", "approved")
    with demo_server.client("clinician") as client:
        sets = client.get(f"/subjects/{subject['id']}/threshold-sets").json()
    approved = next(s for s in sets if s["status"] == "approved")

    # The device follows its session's subject: it applies the new version at a safe moment.
    page.goto("/#/devices")
    row = page.locator(f'[data-hook="devices-row"][data-serial="{DEVICE}"]')
    expect(row.locator('[data-hook="devices-applied"]')).to_contain_text(
        str(approved["version"]), timeout=60_000
    )
    expect(row.locator('[data-hook="devices-sync"]')).to_contain_text("in sync")
    screenshot(page, "e2e-devices-applied")
