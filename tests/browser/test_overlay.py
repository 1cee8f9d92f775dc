"""Subject page: the trials of SIM-004 overlaid at W-SA, drawn, summarised, and redrawn."""

from __future__ import annotations

import re

from playwright.sync_api import Page, expect

from .conftest import DemoServer, login, screenshot

TIMEOUT_MS = 60_000
CODE = "SIM-004"


def test_overlay_panel_draws_and_names_the_threshold(page: Page, demo_server: DemoServer) -> None:
    with demo_server.client("clinician") as client:
        subject = next(s for s in client.get("/subjects").json() if s["code"] == CODE)
    login(page, demo_server, "clinician")
    page.goto(f"/#/subjects/{subject['id']}")
    section = page.locator('[data-hook="subject-overlay"]')
    plot = section.locator('[data-hook="overlay-plot"]')
    expect(section.locator('[data-hook="overlay-transition"]')).to_have_value("W-SA")
    expect(plot).to_have_attribute("data-drawn", "true", timeout=TIMEOUT_MS)
    expect(plot).to_have_attribute("role", "img")
    summary = section.locator('[data-hook="overlay-summary"]')
    # "ICF-1 at the 12 W-SA instances: 41.2–47.9°, below W-SA 50.52° in 12 of 12."
    pattern = re.compile(r"ICF-1 at the \d+ W-SA instances?: .*(below|above) W-SA \d+\.\d\d°")
    expect(summary).to_have_text(pattern, timeout=TIMEOUT_MS)
    expect(plot).to_have_attribute("aria-label", re.compile(r"W-SA \d+\.\d\d°"))
    assert plot.locator(".main-svg").count() >= 1
    screenshot(page, "subject-overlay", element=section)

    # another transition and a narrower window redraw it: θ̇ and ICF-3 for W-S
    section.locator('[data-hook="overlay-transition"]').select_option("W-S")
    expect(summary).to_have_text(re.compile(r"ICF-3 at the \d+ W-S instances?"), timeout=TIMEOUT_MS)
    section.locator('[data-hook="overlay-window"]').fill("1.5")
    section.locator('[data-hook="overlay-window"]').dispatch_event("change")
    expect(plot).to_have_attribute("data-drawn", "true", timeout=TIMEOUT_MS)
    expect(summary).to_have_text(re.compile(r"W-S -?\d+\.\d\d°/s"), timeout=TIMEOUT_MS)
    screenshot(page, "subject-overlay-w-s", element=section)
