"""Browser tests: the dashboard in the Debian chromium (Playwright, ``executable_path``).

Playwright never downloads a browser here: it drives ``/usr/bin/chromium`` (``.ci/run``
installs it with apt-get when it is missing). On a machine without it the tests skip with
the reason, unless ``EXOTUNE_REQUIRE_BROWSER=1`` (set by ``.ci/run``) makes that a failure.

Every page a test opens is watched: a request to any origin but the server's, an uncaught
script error or a console error (a Content-Security-Policy violation is one) fails the test.
Screenshots go to ``tests/browser/screenshots/`` (not committed); with
``EXOTUNE_UPDATE_SCREENSHOTS=1`` the ones named for the docs are also written to
``docs/screenshots/``.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import pytest

EXOTUNE = str(Path(sys.executable).with_name("exotune"))
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
REPO = Path(__file__).resolve().parents[2]
SCREENSHOTS = Path(__file__).parent / "screenshots"
DOC_SCREENSHOTS = REPO / "docs" / "screenshots"
DEMO_START_TIMEOUT_S = 300.0
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]

try:
    from playwright.sync_api import Browser, ConsoleMessage, Page, Request, sync_playwright
except ImportError:  # pragma: no cover - dev extra missing
    sync_playwright = None


def _require_browser() -> None:
    reason = None
    if sync_playwright is None:
        reason = "playwright is not installed (pip install -e '.[dev]')"
    elif not Path(CHROMIUM).exists():
        reason = f"no chromium at {CHROMIUM} (apt-get install chromium)"
    if reason is None:
        return
    if os.environ.get("EXOTUNE_REQUIRE_BROWSER") == "1":
        pytest.fail(f"browser tests are required here but cannot run: {reason}")
    pytest.skip(f"browser tests skipped: {reason}")


def free_port() -> int:
    """A TCP port that was free a moment ago on loopback."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


@dataclass
class Account:
    role: str
    email: str
    password: str


@dataclass
class DemoServer:
    """A real ``exotune serve --demo`` process on a free port, with its demo accounts."""

    url: str
    data_dir: Path
    env: dict[str, str]
    accounts: dict[str, Account] = field(default_factory=dict)

    def client(self, role: str = "admin") -> httpx.Client:
        """An httpx client logged in with a bearer token as the demo account of ``role``."""
        account = self.accounts[role]
        response = httpx.post(
            f"{self.url}/api/v1/auth/token",
            data={"username": account.email, "password": account.password},
            timeout=30,
        )
        response.raise_for_status()
        token = response.json()["access_token"]
        return httpx.Client(
            base_url=f"{self.url}/api/v1",
            headers={"Authorization": f"Bearer {token}"},
            timeout=30,
        )

    def log(self) -> str:
        """What the server printed so far."""
        return (self.data_dir / "server.log").read_text(errors="replace")


def _read_accounts(path: Path) -> dict[str, Account]:
    accounts = {}
    for line in path.read_text().splitlines():
        if line.startswith("#") or not line.strip():
            continue
        role, email, password = line.split()
        accounts[role] = Account(role, email, password)
    return accounts


def start_demo_server(
    data_dir: Path, **extra_env: str
) -> tuple[subprocess.Popen[bytes], DemoServer]:
    """Start ``exotune serve --demo`` in ``data_dir``; return once ``/readyz`` answers."""
    port = free_port()
    env = {
        **os.environ,
        "EXOTUNE_DATA_DIR": str(data_dir),
        "EXOTUNE_PORT": str(port),
        "EXOTUNE_JOB_POOL": "thread",
        **extra_env,
    }
    env.pop("EXOTUNE_DATABASE_URL", None)
    data_dir.mkdir(parents=True, exist_ok=True)
    with (data_dir / "server.log").open("wb") as log:
        process = subprocess.Popen(
            [EXOTUNE, "serve", "--demo"], env=env, stdout=log, stderr=subprocess.STDOUT
        )
    server = DemoServer(f"http://127.0.0.1:{port}", data_dir, env)
    # Seeding runs a BO job: beside other xdist workers on 2 cores it took over 120 s.
    deadline = time.monotonic() + DEMO_START_TIMEOUT_S
    while True:
        if process.poll() is not None:
            raise AssertionError(f"exotune serve --demo exited:\n{server.log()}")
        try:
            if httpx.get(f"{server.url}/readyz", timeout=2).status_code == 200:
                break
        except httpx.TransportError:
            pass
        if time.monotonic() > deadline:
            process.kill()
            raise AssertionError(f"exotune serve --demo never became ready:\n{server.log()}")
        time.sleep(0.2)
    server.accounts = _read_accounts(data_dir / "demo-accounts.txt")
    return process, server


def stop_server(process: subprocess.Popen[bytes]) -> None:
    """SIGTERM (uvicorn's graceful shutdown), then SIGKILL after 30 s."""
    process.send_signal(signal.SIGTERM)
    try:
        process.wait(timeout=30)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()


@pytest.fixture(scope="module")
def demo_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DemoServer]:
    """One demo server per test module (seeded subjects, devices, accounts, a BO job)."""
    _require_browser()
    process, server = start_demo_server(tmp_path_factory.mktemp("demo") / "data")
    try:
        yield server
    finally:
        stop_server(process)


@pytest.fixture
def simulator(
    demo_server: DemoServer, tmp_path: Path
) -> Iterator[Callable[[int, str], subprocess.Popen[bytes]]]:
    """``start(device_id, serial)``: ``exotune device simulate`` for that demo device, with a
    fresh token (rotated as admin), walking a typical subject in real time until the test
    ends (then killed). The device streams whichever trial its twin says is active."""
    processes: list[subprocess.Popen[bytes]] = []

    def start(device_id: int, serial: str) -> subprocess.Popen[bytes]:
        with demo_server.client("admin") as admin:
            response = admin.post(f"/devices/{device_id}/rotate-token")
            response.raise_for_status()
            served = admin.get("/device/signing-key")  # provisioned, as the README does
            served.raise_for_status()
        key_file = tmp_path / "server-key.pem"
        key_file.write_text(served.json()["pem"])
        token_file = tmp_path / "device-token"
        token_file.write_text(response.json()["token"])
        token_file.chmod(0o600)
        with (tmp_path / "simulator.log").open("wb") as log:
            process = subprocess.Popen(
                [
                    EXOTUNE, "device", "simulate", "--server", demo_server.url,
                    "--token-file", str(token_file), "--serial", serial,
                    "--server-key", str(key_file),
                    "--state", str(tmp_path / "device-state"), "--realtime", "--trials", "0",
                    "--status-every-s", "0", "--drain-timeout-s", "0",
                ],
                stdout=log, stderr=subprocess.STDOUT,
            )  # fmt: skip
        processes.append(process)
        return process

    try:
        yield start
    finally:
        for process in processes:
            process.kill()
            process.wait(timeout=30)


@pytest.fixture(scope="package")
def browser() -> Iterator[Browser]:
    """The Debian chromium, headless, driven by Playwright (no browser download).

    Package-scoped: Playwright's sync API keeps an event loop in the main thread while it
    runs, which would stop every later async test ("Cannot run the event loop while another
    loop is running"); it ends with the browser tests."""
    _require_browser()
    assert sync_playwright is not None
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(
            executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS
        )
        try:
            yield chromium
        finally:
            chromium.close()


@dataclass
class Watch:
    """What a page did that a dashboard must never do."""

    origin: str
    outside_requests: list[str] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    allowed_console: list[str] = field(default_factory=list)

    def on_request(self, request: Request) -> None:
        parts = urlsplit(request.url)
        if parts.scheme in ("data", "blob", "about"):
            return
        if f"{parts.scheme}://{parts.netloc}".replace("ws://", "http://") != self.origin:
            self.outside_requests.append(request.url)

    def on_console(self, message: ConsoleMessage) -> None:
        text = message.text
        where = (message.location or {}).get("url", "")
        if message.type == "error" and not any(
            a in text or a in where for a in self.allowed_console
        ):
            self.errors.append(f"console: {text} ({where})")

    def on_page_error(self, error: Any) -> None:
        self.errors.append(f"uncaught: {error}")


@pytest.fixture
def page(browser: Browser, demo_server: DemoServer) -> Iterator[Page]:
    """A fresh browser context (no cookies, no storage) on the demo server, watched."""
    context = browser.new_context(viewport={"width": 1366, "height": 900}, base_url=demo_server.url)
    context.set_default_timeout(15_000)
    tab = context.new_page()
    watch = Watch(demo_server.url)
    tab.on("request", watch.on_request)
    tab.on("console", watch.on_console)
    tab.on("pageerror", watch.on_page_error)
    tab.watch = watch  # type: ignore[attr-defined]
    try:
        yield tab
    finally:
        context.close()
    assert not watch.outside_requests, f"requests beyond the server: {watch.outside_requests}"
    assert not watch.errors, "the page reported errors:\n" + "\n".join(watch.errors)


def allow_console_errors(page: Page, *fragments: str) -> None:
    """Accept console errors containing these fragments (e.g. an expected 401 or 409 answer)."""
    page.watch.allowed_console.extend(fragments)  # type: ignore[attr-defined]


def login(page: Page, server: DemoServer, role: str = "clinician") -> None:
    """Log in through the login form as the demo account of ``role``."""
    account = server.accounts[role]
    page.goto("/#/login")
    page.locator('[data-hook="login-email"]').fill(account.email)
    page.locator('[data-hook="login-password"]').fill(account.password)
    page.locator('[data-hook="login-submit"]').click()
    page.locator('[data-hook="whoami"]').wait_for()
    page.locator("main[data-ready]").wait_for()


def screenshot(
    page: Page, name: str, *, docs: bool = False, full_page: bool = True, element: Any = None
) -> Path:
    """Save a screenshot of the page (or of one ``element``, a locator on it); ``docs`` ones
    also to docs/screenshots when updating."""
    SCREENSHOTS.mkdir(exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    if element is not None:
        element.screenshot(path=str(path))
    else:
        page.screenshot(path=str(path), full_page=full_page)
    if docs and os.environ.get("EXOTUNE_UPDATE_SCREENSHOTS") == "1":
        DOC_SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, DOC_SCREENSHOTS / f"{name}.png")
    return path


# Reports every value the job page's progress bar and status badge take, however fast the SSE events
# come (polling from the test misses some on a loaded machine; the page reloads when a job ends).
_WATCH_JOB = """() => {
  if (window.__exotuneJobWatch) return;
  window.__exotuneJobWatch = true;
  const last = {};
  const report = (kind, value) => {
    if (value === null || value === last[kind]) return;
    last[kind] = value;
    window.exotuneTestJob(kind, value);
  };
  new MutationObserver(() => {
    const bar = document.querySelector('[data-hook="job-progress"]');
    report("progress", bar && bar.getAttribute("value"));
    const status = document.querySelector('[data-hook="job-status"]');
    report("status", status && status.textContent.trim().replace(/…$/, ""));
  }).observe(document, {
    subtree: true, childList: true, characterData: true, attributes: true,
    attributeFilter: ["value"],
  });
}"""


@dataclass
class JobWatch:
    """What the job page showed, in order: progress values and job statuses."""

    progress: list[str] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)


def watch_job(page: Page) -> JobWatch:
    """Record every progress value and status the job page shows from now on (and after reloads)."""
    watch = JobWatch()

    def seen(kind: str, value: str) -> None:
        (watch.progress if kind == "progress" else watch.statuses).append(value)

    page.expose_function("exotuneTestJob", seen)
    page.add_init_script(f"({_WATCH_JOB})()")
    page.evaluate(_WATCH_JOB)
    return watch


class BusyJobQueue:
    """A long BO job that holds the demo server's one job slot, so the next job waits queued.

    A job page opened on a queued job must follow it to the result by its events alone,
    however fast the job itself runs once it starts. Use it in a ``with`` block: the job is
    cancelled at the end of it whatever happened.
    """

    def __init__(self, server: DemoServer, subject_id: int) -> None:
        self._server = server
        with server.client("clinician") as client:
            response = client.post(
                f"/subjects/{subject_id}/tuning-jobs",
                json={"method": "bo", "pair": "W-S/S-W", "iterations": 500},
            )
            response.raise_for_status()
            self.job_id = int(response.json()["id"])
        self.wait_for({"running"})

    def wait_for(self, statuses: set[str]) -> None:
        """Wait (up to a minute) until the blocking job's status is one of ``statuses``."""
        deadline = time.monotonic() + 60
        with self._server.client("clinician") as client:
            while (status := client.get(f"/tuning-jobs/{self.job_id}").json()["status"]) not in (
                statuses
            ):
                assert time.monotonic() < deadline, f"the blocking job stays {status}"
                time.sleep(0.1)

    def release(self) -> None:
        """Cancel the blocking job (unless it has ended) and wait until its slot is free."""
        with self._server.client("clinician") as client:
            answer = client.post(f"/tuning-jobs/{self.job_id}/cancel")
            if answer.status_code != 409:  # 409: it has ended already
                answer.raise_for_status()
        self.wait_for({"cancelled", "succeeded", "failed"})

    def __enter__(self) -> BusyJobQueue:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()  # also when the test failed: later tests need the slot
