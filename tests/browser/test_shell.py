"""The page shell: login, who am I, role-dependent navigation, logout, readable errors."""

from __future__ import annotations

from playwright.sync_api import Page, expect

from .conftest import DemoServer, allow_console_errors, login, screenshot


def test_login_page_refuses_a_wrong_password_with_a_sentence(
    page: Page, demo_server: DemoServer
) -> None:
    allow_console_errors(page, "401")
    # A first visit is sent to the login page: not "expired", no login page as where to go next.
    page.goto("/#/subjects/2")
    expect(page.locator('[data-hook="login-email"]')).to_be_visible()
    assert page.evaluate("window.location.hash") == "#/login?next=%23%2Fsubjects%2F2"
    page.goto("/")
    expect(page.locator('[data-hook="login-email"]')).to_be_visible()
    assert page.evaluate("window.location.hash") == "#/login"
    expect(page.locator('[data-hook="banner-info"]')).to_have_count(0)
    screenshot(page, "login", docs=True)
    page.locator('[data-hook="login-email"]').fill(demo_server.accounts["observer"].email)
    page.locator('[data-hook="login-password"]').fill("not the password")
    page.locator('[data-hook="login-submit"]').click()
    expect(page.locator('[data-hook="login-error"]')).to_have_text("Incorrect email or password.")


def test_navigation_follows_the_role_and_logout_ends_the_session(
    page: Page, demo_server: DemoServer
) -> None:
    login(page, demo_server, "observer")
    expect(page.locator('[data-hook="whoami-role"]')).to_have_text("observer")
    expect(page.locator('[data-hook="nav-subjects"]')).to_be_visible()
    expect(page.locator('[data-hook="nav-audit"]')).to_have_count(0)
    page.goto("/#/audit")
    expect(page.locator("main h1")).to_have_text("Not available for your role")
    page.locator('[data-hook="logout"]').click()
    expect(page.locator('[data-hook="login-email"]')).to_be_visible()
    allow_console_errors(page, "401")
    page.goto("/#/subjects")  # the session is gone: back to the login form
    expect(page.locator('[data-hook="login-email"]')).to_be_visible()

    login(page, demo_server, "admin")
    expect(page.locator('[data-hook="nav-audit"]')).to_be_visible()


def test_pages_carry_a_content_security_policy(page: Page) -> None:
    allow_console_errors(page, "401")  # logged out: the shell's /auth/me is refused
    response = page.goto("/")
    assert response is not None
    policy = response.headers["content-security-policy"]
    assert "script-src 'self'" in policy
    assert "connect-src 'self'" in policy
    script = page.request.get("/static/js/main.js")
    assert script.headers["content-security-policy"] == policy
    assert page.request.get("/static/vendor/plotly.min.js").ok


def test_a_session_that_ends_while_logged_in_says_so(page: Page, demo_server: DemoServer) -> None:
    login(page, demo_server, "observer")
    expect(page.locator('[data-hook="whoami-role"]')).to_have_text("observer")
    allow_console_errors(page, "401")
    page.context.clear_cookies()  # the session is gone on this side: the next request is refused
    page.goto("/#/devices")
    expect(page.locator('[data-hook="login-email"]')).to_be_visible()
    expect(page.locator('[data-hook="banner-info"] [data-hook="banner-text"]')).to_have_text(
        "Your session ended; log in again."
    )
    assert page.evaluate("window.location.hash") == "#/login?next=%23%2Fdevices&expired=1"
