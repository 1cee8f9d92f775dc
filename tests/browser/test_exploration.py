"""Exploration trials in the browser (issue 19, item 4) against a real demo server with them on.

A clinician signs the demo run's candidate for one trial on the live page (a wrong password
shows the server's sentence and creates nothing; a bad time limit is refused before sending),
sees the grant pending and revokes it; an observer sees the grants but no button; a signed
candidate runs on the simulated device for one trial: the page says so in a banner, the grant
counts the chunks the device judged with it, the Devices page shows the single-trial set, and
the trial's stop ends it. The server runs with ``EXOTUNE_EXPLORATION_TRIALS=true``; the panel
with them off (the default) is in test_personalization.py.
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from playwright.sync_api import Page, expect

from .conftest import (
    DemoServer,
    _require_browser,
    allow_console_errors,
    login,
    screenshot,
    start_demo_server,
    stop_server,
)

SUBJECT = "SIM-004"  # the demo's finished run and its candidate are on this subject's session
DEVICE = "EXO-DEMO-2"  # the device of that open session


@pytest.fixture(scope="module")
def demo_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DemoServer]:
    """The demo server of this module, with exploration trials on (they are off by default)."""
    _require_browser()
    process, server = start_demo_server(
        tmp_path_factory.mktemp("demo") / "data", EXOTUNE_EXPLORATION_TRIALS="true"
    )
    try:
        yield server
    finally:
        stop_server(process)


def hook(page: Page, name: str) -> Any:
    return page.locator(f'[data-hook="{name}"]')


def the_session(client: httpx.Client) -> dict[str, Any]:
    """SIM-004's open session on its device, with its run's candidate, once the demo's queued
    BO job of SIM-004 has finished (its proposal would change the subject's version, the
    If-Match of a signature, while a test signs: 412)."""
    subject = next(s for s in client.get("/subjects").json() if s["code"] == SUBJECT)
    deadline = time.monotonic() + 180
    while any(
        j["status"] in ("queued", "running")
        for j in client.get(f"/subjects/{subject['id']}/tuning-jobs").raise_for_status().json()
    ):
        assert time.monotonic() < deadline, "the demo's tuning jobs did not finish in 180 s"
        time.sleep(0.5)
    device = next(d for d in client.get("/devices").json() if d["serial"] == DEVICE)
    sessions = client.get("/sessions", params={"device_id": device["id"], "open": True}).json()
    visit = next(s for s in sessions if s["subject_id"] == subject["id"])
    run = client.get(f"/sessions/{visit['id']}/personalization-runs").json()[0]
    assert run["candidate"] is not None, run
    return {"subject_id": subject["id"], "device_id": device["id"], "session_id": visit["id"],
            "candidate": run["candidate"], "started_from": run["started_from"]}  # fmt: skip


def grants(client: httpx.Client, session_id: int) -> list[dict[str, Any]]:
    answer = client.get(f"/sessions/{session_id}/exploration-grants")
    answer.raise_for_status()
    return list(answer.json())


def sign_by_api(server: DemoServer, client: httpx.Client, found: dict[str, Any]) -> dict[str, Any]:
    """Sign the candidate for the next trial as the demo clinician, over REST."""
    etag = client.get(f"/subjects/{found['subject_id']}/threshold-sets").headers["etag"]
    answer = client.post(
        f"/threshold-sets/{found['candidate']['set_id']}/explore",
        json={"session_id": found["session_id"], "password": server.accounts["clinician"].password},
        headers={"If-Match": etag},
    )
    assert answer.status_code == 201, answer.text
    return dict(answer.json())


def open_live(page: Page, found: dict[str, Any]) -> None:
    page.goto(f"/#/live?subject={found['subject_id']}&device={found['device_id']}")
    expect(page.locator('main[data-ready="live"]')).to_be_visible()
    expect(hook(page, "live-explore")).to_be_visible()


def test_a_clinician_signs_the_candidate_for_one_trial_and_revokes_it(
    page: Page, demo_server: DemoServer
) -> None:
    allow_console_errors(page, "403")  # the wrong password's answer
    client = demo_server.client("clinician")
    found = the_session(client)
    candidate = found["candidate"]
    assert grants(client, found["session_id"]) == []
    login(page, demo_server, "clinician")
    open_live(page, found)
    expect(hook(page, "live-explore-none")).to_be_visible()
    sign = hook(page, "live-explore-sign")
    expect(sign).to_have_attribute("data-set-id", str(candidate["set_id"]))
    expect(sign).to_have_text(f"Sign candidate v{candidate['version']} for one trial…")

    sign.click()
    dialog = hook(page, "explore-dialog")
    expect(dialog).to_be_visible()
    expect(hook(page, "explore-meaning")).to_contain_text(
        f"The device runs v{candidate['version']} for the next trial started in session "
        f"{found['session_id']}"
    )
    expect(hook(page, "explore-meaning")).to_contain_text("when it loses the connection")
    expect(hook(page, "explore-duration")).to_have_value("300")
    screenshot(page, "exploration-dialog", docs=True, full_page=False)
    # The demo subject has no approved set: the changes are from the Table I defaults.
    expect(dialog).to_contain_text("What it changes from the Table I defaults:")
    before, after = found["started_from"]["thresholds"], candidate["thresholds"]
    moved = [t for t in after if abs(after[t] - before[t]) > 1e-9]
    assert moved  # (the demo's candidate changes W-SA and SA-W)
    expect(page.locator('[data-hook="explore-changed"] li')).to_have_count(len(moved))
    for t in moved:
        line = page.locator(f'[data-hook="explore-changed"] li[data-transition="{t}"]')
        expect(line).to_have_text(re.compile(rf"^{re.escape(t)} {before[t]:.2f} → {after[t]:.2f} "))

    # A time limit outside 10–900 s is refused before anything is sent.
    hook(page, "explore-password").fill(demo_server.accounts["clinician"].password)
    hook(page, "explore-duration").fill("5")
    hook(page, "explore-submit").click()
    expect(hook(page, "explore-error")).to_have_text(
        "Enter a time limit of 10 to 900 whole seconds."
    )
    assert grants(client, found["session_id"]) == []

    # A wrong password: the server's sentence, and no grant.
    hook(page, "explore-duration").fill("120")
    hook(page, "explore-password").fill("not the password")
    with page.expect_response(re.compile(r"/threshold-sets/\d+/explore$")) as refused:
        hook(page, "explore-submit").click()
    assert refused.value.status == 403
    detail = refused.value.json()["detail"]
    assert "password is not correct" in detail
    expect(hook(page, "explore-error")).to_have_text(detail)
    expect(hook(page, "explore-password")).to_have_value("")
    assert grants(client, found["session_id"]) == []
    screenshot(page, "exploration-dialog-refused")

    hook(page, "explore-password").fill(demo_server.accounts["clinician"].password)
    hook(page, "explore-submit").click()
    expect(dialog).to_have_count(0)
    row = page.locator('[data-hook="live-explore-grants"] tbody tr')
    expect(row).to_have_count(1)
    expect(row).to_have_attribute("data-status", "pending")
    expect(row).to_have_attribute("data-set-id", str(candidate["set_id"]))
    [grant] = grants(client, found["session_id"])
    assert (grant["status"], grant["max_duration_s"]) == ("pending", 120)
    assert grant["threshold_set_id"] == candidate["set_id"]
    assert grant["granted_by_email"] == demo_server.accounts["clinician"].email
    expect(row).to_have_attribute("data-grant-id", str(grant["id"]))
    expect(row).to_contain_text(f"v{candidate['version']}")
    expect(row).to_contain_text(demo_server.accounts["clinician"].email)
    expect(row).to_contain_text("120 s")
    expect(hook(page, "live-explore-sign")).to_have_count(0)  # one grant at a time
    expect(hook(page, "live-explore-busy")).to_contain_text(f"Grant {grant['id']} is pending")
    expect(hook(page, "live-explore-banner")).to_be_empty()  # no trial runs it yet

    page.locator(f'[data-hook="live-explore-revoke"][data-grant-id="{grant["id"]}"]').click()
    expect(row).to_have_attribute("data-status", "revoked")
    assert grants(client, found["session_id"])[0]["status"] == "revoked"
    expect(hook(page, "live-explore-revoke")).to_have_count(0)
    expect(hook(page, "live-explore-sign")).to_be_visible()  # it can be signed again


def test_an_observer_sees_the_grants_but_signs_and_revokes_nothing(
    page: Page, demo_server: DemoServer
) -> None:
    client = demo_server.client("clinician")
    found = the_session(client)
    grant = sign_by_api(demo_server, client, found)
    try:
        login(page, demo_server, "observer")
        open_live(page, found)
        row = page.locator(f'[data-hook="live-explore-grants"] tr[data-grant-id="{grant["id"]}"]')
        expect(row).to_have_attribute("data-status", "pending")
        expect(hook(page, "live-explore-observer")).to_be_visible()
        expect(hook(page, "live-explore-sign")).to_have_count(0)
        expect(hook(page, "live-explore-revoke")).to_have_count(0)
        # The clinician revokes it elsewhere: the observer's list follows (it polls while pending).
        client.post(f"/exploration-grants/{grant['id']}/revoke").raise_for_status()
        expect(row).to_have_attribute("data-status", "revoked")
    finally:
        client.post(f"/exploration-grants/{grant['id']}/revoke")  # (409 when revoked already)


def test_an_exploration_trial_runs_the_candidate_on_the_device_for_that_trial_only(
    page: Page, demo_server: DemoServer, simulator: Any
) -> None:
    allow_console_errors(page, "409")
    client = demo_server.client("clinician")
    found = the_session(client)
    version = found["candidate"]["version"]
    grant = sign_by_api(demo_server, client, found)
    simulator(found["device_id"], DEVICE)
    login(page, demo_server, "clinician")
    open_live(page, found)
    row = page.locator(f'[data-hook="live-explore-grants"] tr[data-grant-id="{grant["id"]}"]')
    expect(row).to_have_attribute("data-status", "pending")
    banner = hook(page, "live-explore-banner")
    expect(banner).to_be_empty()
    # The device must see the trial start (a device that first hears of a trial already
    # recording refuses its single-trial document): wait until it is online first.
    expect(hook(page, "live-status-device")).to_have_attribute(
        "data-state", "online", timeout=60_000
    )

    hook(page, "live-start").click()
    expect(hook(page, "live-trial")).to_have_attribute("data-status", "recording")
    trial_id = int(hook(page, "live-trial").get_attribute("data-trial-id"))
    expect(row).to_have_attribute("data-status", "in_force")
    expect(banner).to_have_attribute("role", "status")
    expect(banner).to_have_attribute("data-grant-id", str(grant["id"]))
    expect(banner).to_contain_text(
        f"Exploration trial: candidate v{version} is running on the device for this trial only."
    )
    # The device applies it at its first safe moment and reports it with each chunk.
    expect(row).not_to_have_attribute("data-exploration-chunks", "0", timeout=60_000)
    shown = client.get(f"/exploration-grants/{grant['id']}").json()
    assert shown["trial_id"] == trial_id
    assert shown["chunks"]["exploration"] > 0
    expect(hook(page, "live-status-exploration")).to_have_text(
        f" · single trial: candidate v{version}"
    )
    expect(hook(page, "live-explore-sign")).to_have_count(0)
    expect(hook(page, "live-explore-busy")).to_contain_text(f"Grant {grant['id']} is in force")
    screenshot(page, "exploration-live-trial", docs=True)
    screenshot(page, "exploration-grants", docs=True, element=hook(page, "live-explore"))

    # The Devices page, in another tab, shows the single-trial set the device runs.
    devices = page.context.new_page()
    try:
        devices.goto("/#/devices")
        cell = devices.locator(f'tr[data-serial="{DEVICE}"] [data-hook="devices-exploration"]')
        expect(cell).to_have_attribute("data-version", str(version))
        expect(cell).to_have_attribute("data-status", "in_force", timeout=30_000)
        expect(cell).to_contain_text(f"candidate v{version} for trial")
        expect(cell).to_contain_text("device: running it")
        screenshot(devices, "exploration-devices")
    finally:
        devices.close()

    hook(page, "live-stop").click()
    expect(hook(page, "live-trial")).to_have_attribute("data-status", "stopped")
    expect(row).to_have_attribute("data-status", "done")
    expect(banner).to_be_empty()
    expect(hook(page, "live-status-exploration")).to_have_count(0)  # (the device list, polled)
    ended = client.get(f"/exploration-grants/{grant['id']}").json()
    assert (ended["status"], ended["end_reason"]) == ("done", "the trial stopped")
    expect(row).to_have_attribute("data-exploration-chunks", str(ended["chunks"]["exploration"]))
    twin = [d for d in client.get("/devices").json() if d["serial"] == DEVICE][0]
    assert twin["exploration_desired"] is None  # no longer served: the device goes back
