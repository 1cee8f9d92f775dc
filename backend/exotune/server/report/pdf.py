"""Print the report's HTML to PDF with headless Chromium (Debian's ``chromium`` package).

One render at a time per process (a Chromium takes a few hundred MB): a request that finds
another printing is refused at once (503 with Retry-After) rather than waiting, so waiting
requests hold no worker thread; a render that does not finish within ``RENDER_TIMEOUT_S``
is killed. The HTML goes through a temporary file
that Chromium opens as ``file://`` (the document loads nothing else: everything is inline).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import threading
from pathlib import Path

from ..errors import AppError
from ..lru import Lru

RENDER_TIMEOUT_S = 60.0
#: What a request refused while another prints is told to wait (a print takes a few seconds).
RETRY_AFTER_S = 5
CANDIDATES = ("chromium", "chromium-browser", "google-chrome")
#: PDFs kept per process, by the report's content key (a fuzzer or a reload asks again).
CACHE_SIZE = 16

_render_lock = threading.Lock()
_cache: Lru[bytes] = Lru(CACHE_SIZE)


class RendererUnavailableError(AppError):
    """The PDF cannot be rendered here: Chromium is missing or failed."""

    status_code = 503


class RendererBusyError(RendererUnavailableError):
    """Another report is being printed in this process: try again after ``RETRY_AFTER_S``."""

    def __init__(self) -> None:
        super().__init__(
            "Another report is being printed to PDF right now; try again in a few seconds "
            "(Retry-After), or download the HTML report and print it from a browser.",
            headers={"Retry-After": str(RETRY_AFTER_S)},
        )


def find_chromium(configured: str | None) -> str:
    """The Chromium to run: ``configured`` (EXOTUNE_CHROMIUM_PATH), else one on PATH."""
    if configured:
        path = Path(configured)
        if path.is_file():
            return str(path)
        raise RendererUnavailableError(
            f"EXOTUNE_CHROMIUM_PATH is {configured!r}, which is not a file: install Chromium "
            "(Debian: apt-get install chromium) and point EXOTUNE_CHROMIUM_PATH at it, or "
            "unset it to use the chromium on PATH. The HTML report works without it."
        )
    for name in CANDIDATES:
        found = shutil.which(name)
        if found:
            return found
    raise RendererUnavailableError(
        "The PDF report needs headless Chromium, and none of chromium, chromium-browser or "
        "google-chrome is on PATH: install it (Debian: apt-get install chromium) or set "
        "EXOTUNE_CHROMIUM_PATH. The HTML report works without it."
    )


def html_to_pdf(
    html: str, *, chromium: str, key: str | None = None, timeout_s: float = RENDER_TIMEOUT_S
) -> bytes:
    """Print ``html`` to PDF (A4, no header/footer); cached by ``key`` when given.

    Never waits for another print: busy is ``RendererBusyError`` (503, Retry-After) at once.
    """
    cached = _cached(key)
    if cached is not None:
        return cached
    if not _render_lock.acquire(blocking=False):
        raise RendererBusyError()
    try:
        cached = _cached(key)  # printed by the request that held the lock just now
        if cached is not None:
            return cached
        return _print(html, chromium=chromium, key=key, timeout_s=timeout_s)
    finally:
        _render_lock.release()


def _cached(key: str | None) -> bytes | None:
    return None if key is None else _cache.get(key)


def _print(html: str, *, chromium: str, key: str | None, timeout_s: float) -> bytes:
    with tempfile.TemporaryDirectory(prefix="exotune-report-") as tmp:
        source, target = Path(tmp) / "report.html", Path(tmp) / "report.pdf"
        source.write_text(html, encoding="utf-8")
        command = [
            chromium,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-dev-shm-usage",
            "--no-first-run",
            "--no-default-browser-check",
            "--disable-extensions",
            "--no-pdf-header-footer",
            f"--user-data-dir={Path(tmp) / 'profile'}",
            f"--print-to-pdf={target}",
            source.as_uri(),
        ]
        try:  # a session of its own: on a timeout its renderer processes go with it
            process = subprocess.Popen(
                command,
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                start_new_session=True,
            )
        except OSError as exc:
            raise RendererUnavailableError(
                f"Chromium ({chromium}) cannot be started: {exc.strerror or exc}. Install "
                "Chromium (Debian: apt-get install chromium) or set EXOTUNE_CHROMIUM_PATH."
            ) from None
        try:
            _, stderr = process.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.communicate()
            raise RendererUnavailableError(
                f"Chromium did not print the report within {timeout_s:.0f} s; try again, or "
                "download the HTML report and print it from a browser."
            ) from None
        if not target.is_file() or target.stat().st_size == 0:
            tail = stderr.decode(errors="replace").strip().splitlines()[-1:] or [""]
            raise RendererUnavailableError(
                f"Chromium ({chromium}) exited with status {process.returncode} without writing "
                f"the PDF ({tail[0][:200]}); check that it runs headless on this machine, or "
                "set EXOTUNE_CHROMIUM_PATH to one that does."
            )
        pdf = target.read_bytes()
    if key is not None:
        _cache.put(key, pdf)
    return pdf
