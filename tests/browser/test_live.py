"""The live session page end to end: a real demo server, the real device simulator streaming.

An observer may not put a device on a subject (only a clinician binds devices to subjects,
issue 17 #6): the page says so and ends nothing. The clinician ends the device's open session
of another subject, starts a trial, watches the chunks arrive, labels with the keyboard (raw
and latency-corrected times), undoes, edits, reloads mid-trial, loses the network for label
posts and gets it back: every label reaches the server exactly once. Then the trial stops and
the page offers its review.
"""

from __future__ import annotations

import json
import re
import time
from typing import Any

import httpx
import pytest
from playwright.sync_api import Page, expect

from .conftest import DemoServer, allow_console_errors, login, screenshot

DEVICE = "EXO-DEMO-1"
SUBJECT = "SIM-001"
OTHER = "SIM-003"  # the subject whose open session the clinician's trial ends
ROWS = '[data-hook="live-label"]'
LABEL_POSTS = "**/api/v1/trials/*/labels"


def hook(page: Page, name: str) -> Any:
    return page.locator(f'[data-hook="{name}"]')


def ids(client: httpx.Client) -> tuple[int, int]:
    subject = next(s for s in client.get("/subjects").json() if s["code"] == SUBJECT)
    device = next(d for d in client.get("/devices").json() if d["serial"] == DEVICE)
    return subject["id"], device["id"]


def server_labels(client: httpx.Client, trial_id: int) -> list[dict[str, Any]]:
    response = client.get(f"/trials/{trial_id}/labels")
    response.raise_for_status()
    labels: list[dict[str, Any]] = response.json()
    return labels


def wait_for(predicate: Any, what: str, timeout_s: float = 15.0) -> None:
    """Poll the server until ``predicate()`` holds (labels reach it after the page's POST)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.2)


def drawn_seq(page: Page) -> int:
    value = page.evaluate("() => window.exotuneLive ? window.exotuneLive.lastDrawnSeq : null")
    return -1 if value is None else int(value)


def wait_for_chunks(page: Page, beyond: int) -> None:
    page.wait_for_function(
        f"() => window.exotuneLive && window.exotuneLive.lastDrawnSeq > {beyond}",
        timeout=30_000,
    )


def block_label_posts(page: Page, trial_id: int) -> None:
    """Make the page's label requests fail, and wait until a request of the page does."""
    page.route(LABEL_POSTS, lambda route: route.abort())
    probe = "url => fetch(url).then(() => 'through', () => 'blocked')"
    deadline = time.monotonic() + 10
    while page.evaluate(probe, f"/api/v1/trials/{trial_id}/labels") != "blocked":
        assert time.monotonic() < deadline, "label requests still reach the server"
        page.wait_for_timeout(100)


def press(page: Page, key: str, expected_rows: int) -> None:
    page.keyboard.press(key)
    expect(page.locator(ROWS)).to_have_count(expected_rows)


def test_an_observer_cannot_put_a_device_on_a_subject(page: Page, demo_server: DemoServer) -> None:
    client = demo_server.client("observer")
    subject_id, device_id = ids(client)
    before = client.get("/sessions", params={"device_id": device_id, "open": True}).json()
    login(page, demo_server, "observer")
    page.goto(f"/#/live?subject={subject_id}&device={device_id}")
    expect(page.locator('main[data-ready="live"]')).to_be_visible()
    hook(page, "live-start").click()
    notice = hook(page, "live-needs-clinician")
    expect(notice).to_contain_text(f"{DEVICE} has no open session of {SUBJECT}")
    expect(notice).to_contain_text("Only a clinician may put a device on a subject")
    expect(hook(page, "live-end-session")).to_have_count(0)  # nothing offered to end
    after = client.get("/sessions", params={"device_id": device_id, "open": True}).json()
    assert after == before

    # The server refuses it too, whatever the page does.
    refused = client.post("/sessions", json={"subject_id": subject_id, "device_id": device_id})
    assert refused.status_code == 403
    assert "Only a clinician may open a session with device" in refused.json()["detail"]


def test_clinician_starts_and_labels_a_streaming_trial_through_reload_and_network_loss(
    page: Page, demo_server: DemoServer, simulator: Any
) -> None:
    allow_console_errors(page, "ERR_FAILED")  # the label posts this test makes fail on purpose
    client = demo_server.client("clinician")
    subject_id, device_id = ids(client)
    login(page, demo_server, "clinician")
    page.goto(f"/#/live?subject={subject_id}&device={device_id}")
    expect(page.locator('main[data-ready="live"]')).to_be_visible()
    expect(hook(page, "live-subject")).to_have_value(str(subject_id))
    expect(hook(page, "live-device")).to_have_value(str(device_id))
    expect(hook(page, "live-status-clock")).to_have_attribute("data-offset-s", re.compile(r"\S"))
    expect(hook(page, "live-mode-walk")).to_be_disabled()

    # The device is in another subject's open session: the page offers to end it.
    other = next(s for s in client.get("/subjects").json() if s["code"] == OTHER)
    opened = client.post("/sessions", json={"subject_id": other["id"], "device_id": device_id})
    assert opened.status_code == 201, opened.text
    hook(page, "live-start").click()
    expect(hook(page, "live-conflict")).to_contain_text(f"{DEVICE} is in session")
    expect(hook(page, "live-conflict")).to_contain_text(OTHER)
    hook(page, "live-end-session").click()
    expect(hook(page, "live-stop")).to_be_visible()
    trial_id = int(hook(page, "live-trial").get_attribute("data-trial-id"))
    expect(hook(page, "live-trial")).to_have_attribute("data-status", "recording")
    stored = page.evaluate("() => JSON.parse(localStorage.getItem('exotune.live.trial.v1'))")
    assert stored["trial_id"] == trial_id
    open_sessions = client.get("/sessions", params={"device_id": device_id, "open": True}).json()
    assert [s["subject_id"] for s in open_sessions] == [subject_id]

    # The simulated exoskeleton sees the active trial in its twin and streams into it.
    device = simulator(device_id, DEVICE)
    wait_for_chunks(page, 5)
    expect(hook(page, "live-status-ws")).to_have_attribute("data-state", "open")
    expect(hook(page, "live-status-ws")).to_have_attribute("data-data", "receiving")
    expect(hook(page, "live-status-ws")).to_have_text("live: receiving")
    device_status = hook(page, "live-status-device")
    expect(device_status).to_have_attribute("data-state", "online", timeout=20_000)
    expect(device_status).to_contain_text(DEVICE)
    expect(device_status).to_contain_text("seen")
    expect(device_status).to_contain_text("Table I defaults")  # the applied thresholds
    expect(hook(page, "live-plot")).to_have_attribute("data-drawn", "true")
    expect(hook(page, "live-device-mode").locator(".mode")).to_be_visible()

    # Label with the keyboard: raw press time and the 0.25 s default correction.
    press(page, "w", 1)
    press(page, "s", 2)
    newest = page.locator(ROWS).first
    expect(newest).to_have_attribute("data-mode", "sit")
    expect(newest).to_have_attribute("data-state", "saved")
    raw = float(newest.get_attribute("data-raw-t-s"))
    corrected = float(newest.get_attribute("data-corrected-t-s"))
    assert raw - corrected == pytest.approx(0.25)
    expect(newest.locator('[data-hook="live-label-correction"]')).to_have_text("−0.25 s")

    # The reaction latency is the observer's own setting (PATCH /auth/me); typing it
    # (letters included) must not label anything.
    hook(page, "live-latency").click()
    page.keyboard.press("Control+a")
    page.keyboard.type("0.3wasd")
    expect(page.locator(ROWS)).to_have_count(2)
    hook(page, "live-latency").fill("0.3")
    hook(page, "live-latency-save").click()
    expect(hook(page, "live-latency-form")).to_have_attribute("data-saved", "0.3")
    assert client.get("/auth/me").json()["reaction_latency_s"] == pytest.approx(0.3)
    page.locator("h1").click()  # leave the input: shortcuts work again
    press(page, "a", 3)
    press(page, "d", 4)
    expect(page.locator(ROWS).first).to_have_attribute("data-latency-correction-s", "0.3")
    wait_for(lambda: len(server_labels(client, trial_id)) == 4, "4 labels on the server")
    on_server = server_labels(client, trial_id)
    assert [x["mode"] for x in on_server] == ["walk", "sit", "stair_ascent", "stair_descent"]
    assert [x["latency_correction_s"] for x in on_server] == pytest.approx([0.25, 0.25, 0.3, 0.3])
    for label in on_server:
        assert label["pressed_t_s"] - label["corrected_t_s"] == pytest.approx(
            label["latency_correction_s"]
        )
        assert abs(label["pressed_t_s"] - time.time()) < 120  # server UNIX time

    # Backspace undoes the last label (DELETE on the server).
    page.keyboard.press("Backspace")
    expect(page.locator(ROWS)).to_have_count(3)
    expect(page.locator(ROWS).first).to_have_attribute("data-mode", "stair_ascent")
    wait_for(lambda: len(server_labels(client, trial_id)) == 3, "the undo on the server")

    # Edit: nudge the walk label 0.1 s earlier, make the stair-ascent one a stair descent.
    walk_row = page.locator(f'{ROWS}[data-mode="walk"]')
    walk_raw = float(walk_row.get_attribute("data-raw-t-s"))
    walk_row.locator('[data-hook="live-label-earlier"]').click()
    page.locator(ROWS).first.locator('[data-hook="live-label-mode-edit"]').select_option(
        "stair_descent"
    )

    def edited() -> bool:
        by_mode = {x["mode"]: x for x in server_labels(client, trial_id)}
        return (
            "stair_descent" in by_mode
            and "walk" in by_mode
            and by_mode["walk"]["pressed_t_s"] == pytest.approx(walk_raw - 0.1)
        )

    wait_for(edited, "the edits on the server")
    expect(page.locator(f'{ROWS}[data-state="saved"]')).to_have_count(3)
    page.evaluate("() => window.scrollTo(0, 0)")
    screenshot(page, "live-session", docs=True)

    # A reload mid-trial returns to the running trial with every label.
    before = {x["client_id"] for x in server_labels(client, trial_id)}
    seen = drawn_seq(page)
    page.reload()
    expect(page.locator('main[data-ready="live"]')).to_be_visible()
    expect(hook(page, "live-trial")).to_have_attribute("data-trial-id", str(trial_id))
    expect(page.locator(ROWS)).to_have_count(3)
    shown = {page.locator(ROWS).nth(i).get_attribute("data-client-id") for i in range(3)}
    assert shown == before
    wait_for_chunks(page, seen)

    # The network drops for label posts: the press waits in the outbox (localStorage),
    # survives a reload, and is sent once the network is back: stored exactly once.
    block_label_posts(page, trial_id)
    press(page, "w", 4)
    pending = page.locator(ROWS).first
    expect(pending).to_have_attribute("data-state", "pending")
    expect(hook(page, "live-status-outbox")).to_have_attribute("data-waiting", "1")
    client_id = pending.get_attribute("data-client-id")
    outbox = json.loads(page.evaluate("() => localStorage.getItem('exotune.outbox.v1')"))
    assert [e["client_id"] for e in outbox] == [client_id]
    page.reload()
    expect(page.locator('main[data-ready="live"]')).to_be_visible()
    expect(page.locator(f'{ROWS}[data-client-id="{client_id}"]')).to_have_attribute(
        "data-state", "pending"
    )
    assert client_id not in {x["client_id"] for x in server_labels(client, trial_id)}
    expect(hook(page, "live-outbox-send")).to_be_visible()
    page.unroute(LABEL_POSTS)
    # the Wi-Fi is back: the browser says so (the outbox also retries on its own, backing off)
    page.evaluate("() => window.dispatchEvent(new Event('online'))")
    expect(page.locator(f'{ROWS}[data-client-id="{client_id}"]')).to_have_attribute(
        "data-state", "saved"
    )
    expect(page.locator(ROWS)).to_have_count(4)  # the others were fetched again, too
    expect(hook(page, "live-status-outbox")).to_have_attribute("data-waiting", "0")
    stored_ids = [x["client_id"] for x in server_labels(client, trial_id)]
    assert stored_ids.count(client_id) == 1
    assert len(stored_ids) == 4
    assert page.evaluate("() => localStorage.getItem('exotune.outbox.v1')") == "[]"

    # A tablet: everything the observer touches is at least 44 px.
    page.set_viewport_size({"width": 1024, "height": 768})
    page.evaluate("() => window.scrollTo(0, 0)")
    for mode in ("walk", "sit", "stair_ascent", "stair_descent"):
        box = hook(page, f"live-mode-{mode}").bounding_box()
        assert box is not None
        assert box["height"] >= 44
        assert box["width"] >= 44
        assert box["y"] + box["height"] <= 768  # the buttons are in view without scrolling
    small = page.evaluate(
        """() => [...document.querySelectorAll('.live button, .live select, .live input')]
            .filter((el) => el.offsetParent !== null)
            .map((el) => el.getBoundingClientRect())
            .filter((r) => r.height < 44).length"""
    )
    assert small == 0
    screenshot(page, "live-session-tablet", full_page=False)

    # The device stops streaming (its process dies) while the trial records: the strip says so.
    device.kill()
    device.wait(timeout=30)
    ws_status = hook(page, "live-status-ws")
    expect(ws_status).to_have_attribute("data-data", "stalled", timeout=15_000)
    expect(ws_status).to_contain_text(
        re.compile(r"live: no data for \d+ s: is the device streaming\?")
    )

    # Stop: the trial ends, the device stops streaming into it, the page offers the review.
    hook(page, "live-stop").click()
    expect(hook(page, "live-review-link")).to_have_attribute("href", f"#/trials/{trial_id}")
    expect(hook(page, "live-trial")).to_have_attribute("data-status", "stopped")
    expect(hook(page, "live-mode-walk")).to_be_disabled()
    assert client.get(f"/trials/{trial_id}").json()["status"] == "stopped"
    assert page.evaluate("() => localStorage.getItem('exotune.live.trial.v1')") is None


def test_a_trial_still_recording_in_the_session_is_offered_to_continue(
    page: Page, demo_server: DemoServer
) -> None:
    """Another browser (or a cleared one) finds the device's running trial and rejoins it."""
    client = demo_server.client("clinician")
    device = next(d for d in client.get("/devices").json() if d["serial"] == "EXO-DEMO-2")
    (visit,) = client.get("/sessions", params={"device_id": device["id"], "open": True}).json()
    running = client.post(f"/sessions/{visit['id']}/trials").json()
    login(page, demo_server, "observer")
    page.goto(f"/#/live?subject={visit['subject_id']}&device={device['id']}")
    expect(page.locator('main[data-ready="live"]')).to_be_visible()
    hook(page, "live-start").click()
    expect(hook(page, "live-running")).to_contain_text(f"Trial {running['number']}")
    hook(page, "live-resume").click()
    expect(hook(page, "live-trial")).to_have_attribute("data-trial-id", str(running["id"]))
    expect(hook(page, "live-status-ws")).to_have_attribute("data-state", "open")
    # No device streams into it: the strip says so instead of "receiving".
    expect(hook(page, "live-status-ws")).to_have_attribute("data-data", "waiting")
    expect(hook(page, "live-status-ws")).to_contain_text("live: connected, no data yet")
    expect(hook(page, "live-labels-empty")).to_be_visible()
    hook(page, "live-mode-sit").click()  # a tap on the button labels as the key does
    expect(page.locator(f'{ROWS}[data-state="saved"]')).to_have_count(1)
    hook(page, "live-stop").click()
    expect(hook(page, "live-review-link")).to_be_visible()
    assert client.get(f"/trials/{running['id']}").json()["status"] == "stopped"
    assert [x["mode"] for x in server_labels(client, running["id"])] == ["sit"]


def clock_s(text: str) -> float:
    """ "1:23.4" (the trial timer) → 83.4."""
    minutes, seconds = text.split(":")
    return int(minutes) * 60 + float(seconds)


def test_labelling_aids_time_the_trial_prompt_the_protocol_take_other_keys_and_warn_when_data_stop(
    page: Page, demo_server: DemoServer, simulator: Any
) -> None:
    client = demo_server.client("clinician")
    created = client.post("/subjects", json={"code": "LAB-AIDS-01", "exo_model": "ewalk"})
    assert created.status_code == 201, created.text
    device = next(d for d in client.get("/devices").json() if d["serial"] == DEVICE)
    for visit in client.get("/sessions", params={"device_id": device["id"], "open": True}).json():
        client.post(f"/sessions/{visit['id']}/end").raise_for_status()
    login(page, demo_server, "clinician")
    page.goto(f"/#/live?subject={created.json()['id']}&device={device['id']}")
    expect(page.locator('main[data-ready="live"]')).to_be_visible()
    expect(hook(page, "live-timer")).to_have_attribute("data-state", "none")
    expect(hook(page, "live-next")).to_have_text("Start a trial: the prompt follows its labels.")

    hook(page, "live-start").click()
    expect(hook(page, "live-trial")).to_have_attribute("data-status", "recording")
    expect(hook(page, "live-timer")).to_have_attribute("data-state", "recording")
    # Nothing streams yet: the warning says so where the observer looks, the timer runs.
    stopped = hook(page, "live-data-stopped")
    expect(stopped).to_be_visible(timeout=10_000)
    expect(stopped).to_contain_text(f"No data from {DEVICE} yet")
    first = clock_s(hook(page, "live-timer").inner_text())
    page.wait_for_timeout(1_200)
    assert clock_s(hook(page, "live-timer").inner_text()) >= first + 1.0

    # The protocol's next mode, its button marked in words; a repeat stays on it, a wrong mode
    # is named, undo puts the prompt back.
    prompt = hook(page, "live-next")
    expect(prompt).to_have_text("Next (step 1 of 7): W Walk")
    walk_tag = hook(page, "live-mode-walk").locator('[data-hook="live-mode-next"]')
    expect(walk_tag).to_be_visible()
    expect(walk_tag).to_have_text("next")
    press(page, "w", 1)
    expect(prompt).to_have_text("Next (step 2 of 7): S Sit")
    expect(walk_tag).to_be_hidden()
    press(page, "s", 2)
    press(page, "s", 3)  # pressed twice: still sitting
    expect(prompt).to_have_text("Next (step 3 of 7): W Walk")
    press(page, "a", 4)
    expect(prompt).to_have_attribute("data-state", "off")
    expect(prompt).to_have_text(
        "Off the protocol: the 4th label is Stair ascent, where it expects Walk. "
        "Correct the label, or choose the protocol None."
    )
    press(page, "Backspace", 3)
    expect(prompt).to_have_text("Next (step 3 of 7): W Walk")
    steps = page.evaluate(
        """async () => {
            const { PROTOCOLS, protocolStep } = await import("/static/js/live/aids.js");
            const p = PROTOCOLS.paper.modes;
            return [protocolStep(p, p), protocolStep(p, []), protocolStep(p, ["sit"]),
                    protocolStep(p, [...p, "sit"])];
        }"""
    )
    assert steps == [
        {"state": "done"},
        {"state": "next", "mode": "walk", "step": 1, "of": 7},
        {"state": "off", "index": 0, "got": "sit", "expected": "walk"},
        {"state": "off", "index": 7, "got": "sit", "expected": None},
    ]
    hook(page, "live-keys").locator("summary").click()  # "Protocol and keys" unfolds
    hook(page, "live-protocol").select_option("free")
    expect(prompt).to_be_hidden()
    expect(page.locator('[data-hook="live-mode-next"]:visible')).to_have_count(0)
    hook(page, "live-protocol").select_option("paper")
    expect(prompt).to_have_text("Next (step 3 of 7): W Walk")

    # Other keys: refused when two modes share one, kept in this browser, through a reload.
    hook(page, "live-key-walk").fill("s")
    hook(page, "live-keys-save").click()
    expect(hook(page, "live-keys-error")).to_have_text(
        "Walk and Sit both have the key S: give each mode its own."
    )
    for mode, key in (("walk", "j"), ("sit", "k"), ("stair_ascent", "l"), ("stair_descent", "m")):
        hook(page, f"live-key-{mode}").fill(key)
    hook(page, "live-keys-save").click()
    expect(hook(page, "live-keys-error")).to_have_text("")
    expect(hook(page, "live-mode-walk").locator("kbd")).to_have_text("J")
    expect(hook(page, "live-mode-walk")).to_have_attribute("aria-keyshortcuts", "J")
    expect(prompt).to_have_text("Next (step 3 of 7): J Walk")
    page.keyboard.press("w")  # no longer a mode key
    press(page, "j", 4)
    expect(prompt).to_have_text("Next (step 4 of 7): L Stair ascent")
    page.evaluate("() => window.scrollTo(0, 0)")
    screenshot(page, "live-labelling-aids", full_page=False, docs=True)
    page.reload()
    expect(page.locator('main[data-ready="live"]')).to_be_visible()
    expect(hook(page, "live-trial")).to_have_attribute("data-status", "recording")
    expect(hook(page, "live-mode-sit").locator("kbd")).to_have_text("K")
    expect(hook(page, "live-next")).to_have_text("Next (step 4 of 7): L Stair ascent")

    # The device streams: the warning goes; it stops: the warning says for how long.
    process = simulator(device["id"], DEVICE)
    wait_for_chunks(page, 5)
    expect(hook(page, "live-data-stopped")).to_be_hidden()
    process.kill()
    process.wait(timeout=30)
    expect(hook(page, "live-data-stopped")).to_be_visible(timeout=10_000)
    expect(hook(page, "live-data-stopped")).to_contain_text(f"No data from {DEVICE} for")
    hook(page, "live-keys").locator("summary").click()
    hook(page, "live-keys-default").click()
    expect(hook(page, "live-mode-walk").locator("kbd")).to_have_text("W")
    hook(page, "live-stop").click()
    expect(hook(page, "live-trial")).to_have_attribute("data-status", "stopped")
    expect(hook(page, "live-data-stopped")).to_be_hidden()
