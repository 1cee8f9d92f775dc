"""Passwords in the dashboard: a reset account goes to Change password at login, and anyone
reaches it from the user menu (issue 17, low finding)."""

from __future__ import annotations

import re

from playwright.sync_api import Page, expect

from .conftest import DemoServer, allow_console_errors, screenshot

TEMPORARY = "temporary gait lab"
NEW = "blue kettle on mars"


def hook(name: str) -> str:
    return f'[data-hook="{name}"]'


def _reset_account(server: DemoServer, email: str) -> None:
    """An observer account whose password an admin has just reset (must change it)."""
    with server.client("admin") as admin:
        created = admin.post(
            "/users", json={"email": email, "role": "observer", "password": "first gait passphrase"}
        )
        created.raise_for_status()
        reset = admin.post(f"/users/{created.json()['id']}/password", json={"password": TEMPORARY})
        reset.raise_for_status()
        assert reset.json()["must_change_password"] is True


def _log_in(page: Page, email: str, password: str, start: str = "/#/login") -> None:
    page.goto(start)
    page.locator(hook("login-email")).fill(email)
    page.locator(hook("login-password")).fill(password)
    page.locator(hook("login-submit")).click()


def _change(page: Page, current: str, new: str, again: str | None = None) -> None:
    page.locator(hook("password-current")).fill(current)
    page.locator(hook("password-new")).fill(new)
    page.locator(hook("password-repeat")).fill(new if again is None else again)
    page.locator(hook("password-submit")).click()


def test_a_reset_account_changes_its_password_at_login(page: Page, demo_server: DemoServer) -> None:
    allow_console_errors(page, "422", "403")  # the refused weak password; nothing else
    email = "reset-observer@demo.exotune.invalid"
    _reset_account(demo_server, email)
    _log_in(page, email, TEMPORARY, start="/#/login?next=%23%2Flive")
    expect(page.locator('main[data-ready="password"]')).to_be_visible()
    expect(page.locator(hook("password-due"))).to_be_visible()
    expect(page.locator(hook("nav-subjects"))).to_have_count(0)  # nothing else to go to yet
    page.goto("/#/live")  # nor by address
    expect(page).to_have_url(re.compile(r"#/password\?next=%23%2Flive$"))
    expect(page.locator('main[data-ready="password"]')).to_be_visible()

    _change(page, TEMPORARY, NEW, again="blue kettle on venus")
    expect(page.locator(hook("password-error"))).to_contain_text("The two new passwords differ")
    _change(page, TEMPORARY, "aaaaaaaaaa")
    expect(page.locator(hook("password-error"))).to_contain_text("too easy to guess")
    expect(page.locator(hook("password-error"))).to_contain_text("choose a longer passphrase")
    screenshot(page, "change-password", docs=True)

    _change(page, TEMPORARY, NEW)
    expect(page.locator(hook("password-done"))).to_be_visible()
    page.locator(hook("password-continue")).click()
    expect(page.locator('main[data-ready="live"]')).to_be_visible()  # where it was going
    expect(page.locator(hook("nav-subjects"))).to_be_visible()

    page.locator(hook("logout")).click()
    expect(page.locator(hook("login-email"))).to_be_visible()
    _log_in(page, email, NEW)
    expect(page.locator('main[data-ready="subjects"]')).to_be_visible()


def test_the_user_menu_leads_to_change_password(page: Page, demo_server: DemoServer) -> None:
    allow_console_errors(page, "403")  # the wrong current password
    email = "menu-observer@demo.exotune.invalid"
    with demo_server.client("admin") as admin:
        created = admin.post(
            "/users", json={"email": email, "role": "observer", "password": TEMPORARY}
        )
        created.raise_for_status()
    _log_in(page, email, TEMPORARY)
    expect(page.locator('main[data-ready="subjects"]')).to_be_visible()
    page.locator(hook("change-password")).click()
    expect(page.locator('main[data-ready="password"]')).to_be_visible()
    expect(page.locator(hook("password-due"))).to_have_count(0)
    _change(page, "not my password", NEW)
    expect(page.locator(hook("password-error"))).to_have_text(
        "The current password is not correct: enter the password you logged in with."
    )
    _change(page, TEMPORARY, NEW)
    expect(page.locator(hook("password-done"))).to_be_visible()
    page.locator(hook("password-continue")).click()
    expect(page.locator('main[data-ready="subjects"]')).to_be_visible()
