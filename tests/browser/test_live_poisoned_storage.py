"""The live page with poisoned values in this browser's storage (issue 20's labelling aids).

Mode keys and the protocol are kept in localStorage, which anything on the machine (or an
older page) may have written: non-strings, huge strings, prototype names. The page must
still load, with the default keys W S A D and the paper's protocol, and report no error.
"""

from __future__ import annotations

import json

import pytest
from playwright.sync_api import Page, expect

from .conftest import DemoServer, login

KEYS_KEY = "exotune.live.keys.v1"
PROTOCOL_KEY = "exotune.live.protocol.v1"

POISONED_KEYS = [
    "not json {",
    json.dumps({"walk": 5, "sit": 6, "stair_ascent": 7, "stair_descent": 8}),
    json.dumps({"walk": ["j"], "sit": ["k"], "stair_ascent": ["l"], "stair_descent": ["m"]}),
    json.dumps({"walk": {"toString": "j"}, "sit": None, "stair_ascent": True}),
    '{"__proto__": {"walk": "j", "sit": "k", "stair_ascent": "l", "stair_descent": "m"}}',
    json.dumps({"walk": "j" * 1_000_000, "sit": "k", "stair_ascent": "l", "stair_descent": "m"}),
    json.dumps(["j", "k", "l", "m"]),
    json.dumps("jklm"),
]


def _live(page: Page, demo_server: DemoServer) -> None:
    client = demo_server.client("clinician")
    subject = client.get("/subjects").json()[0]["id"]
    device = client.get("/devices").json()[0]["id"]
    page.goto(f"/#/live?subject={subject}&device={device}")
    expect(page.locator('main[data-ready="live"]')).to_be_visible()


@pytest.mark.parametrize("poison", POISONED_KEYS)
def test_poisoned_mode_keys_leave_the_defaults(
    page: Page, demo_server: DemoServer, poison: str
) -> None:
    login(page, demo_server, "clinician")
    page.evaluate("([k, v]) => localStorage.setItem(k, v)", [KEYS_KEY, poison])
    _live(page, demo_server)
    for mode, key in (("walk", "W"), ("sit", "S"), ("stair_ascent", "A"), ("stair_descent", "D")):
        expect(page.locator(f'[data-hook="live-mode-{mode}"] kbd')).to_have_text(key)
    assert not _prototype_polluted(page)


@pytest.mark.parametrize("poison", ["toString", "__proto__", "constructor", "hasOwnProperty"])
def test_a_poisoned_protocol_is_the_papers(
    page: Page, demo_server: DemoServer, poison: str
) -> None:
    login(page, demo_server, "clinician")
    page.evaluate("([k, v]) => localStorage.setItem(k, v)", [PROTOCOL_KEY, poison])
    _live(page, demo_server)
    expect(page.locator('[data-hook="live-protocol"]')).to_have_value("paper")
    expect(page.locator('[data-hook="live-next"]')).to_have_text(
        "Start a trial: the prompt follows its labels."
    )


def _prototype_polluted(page: Page) -> bool:
    return bool(page.evaluate("() => 'walk' in {} || 'sit' in {}"))
