"""The subject page's report links: the PDF downloads, the HTML opens (and loads nothing else).

Also the screenshots of docs/report.md: the HTML report as Chromium shows it, page 1 of the
PDF and its page of personalization runs (the demo subject's finished run; rendered with
pdftoppm, or pypdfium2 when that is installed; else not taken).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from pathlib import Path

from playwright.sync_api import Page, expect
from pypdf import PdfReader

from .conftest import DOC_SCREENSHOTS, SCREENSHOTS, DemoServer, login, screenshot

TIMEOUT_MS = 60_000


def _tuned_subject(server: DemoServer) -> dict[str, object]:
    """The demo subject whose BO job has finished (it runs when the server starts)."""
    deadline = time.monotonic() + 90
    with server.client("clinician") as client:
        while True:
            for subject in client.get("/subjects").json():
                jobs = client.get(f"/subjects/{subject['id']}/tuning-jobs").json()
                if any(job["status"] == "succeeded" for job in jobs):
                    return dict(subject)
            assert time.monotonic() < deadline, "the demo's BO job did not finish"
            time.sleep(0.5)


def _page_png(pdf: Path, target: Path, number: int = 1) -> bool:
    """Page ``number`` of ``pdf`` as a PNG; False when neither pdftoppm nor pypdfium2 is there."""
    if shutil.which("pdftoppm"):
        stem = target.with_suffix("")
        page = str(number)
        subprocess.run(
            ["pdftoppm", "-png", "-r", "80", "-f", page, "-l", page, "-singlefile", pdf, stem],
            check=True,
        )
        return True
    try:
        import pypdfium2  # optional: only for this screenshot
    except ImportError:
        return False
    document = pypdfium2.PdfDocument(str(pdf))
    document[number - 1].render(scale=80 / 72).to_pil().save(target)
    document.close()
    return True


def _page_with(pdf: Path, text: str) -> int:
    """The number of the first page of ``pdf`` whose text holds ``text``."""
    pages = PdfReader(pdf).pages
    return next(k for k, page in enumerate(pages, start=1) if text in (page.extract_text() or ""))


def test_report_pdf_button_downloads_a_pdf_and_the_html_opens(
    page: Page, demo_server: DemoServer
) -> None:
    subject = _tuned_subject(demo_server)
    login(page, demo_server, "clinician")
    page.goto(f"/#/subjects/{subject['id']}")
    expect(page.locator('main[data-ready="subject"]')).to_be_attached()
    button = page.locator('[data-hook="subject-report-pdf"]')
    expect(button).to_have_text("Report (PDF)")
    screenshot(page, "subject-report-buttons", full_page=False)
    with page.expect_download(timeout=TIMEOUT_MS) as info:
        button.click()
    download = info.value
    assert download.failure() is None
    assert download.suggested_filename.startswith(f"exotune-report-{subject['code']}-")
    assert download.suggested_filename.endswith(".pdf")
    SCREENSHOTS.mkdir(exist_ok=True)
    saved = SCREENSHOTS / "report.pdf"
    download.save_as(saved)
    assert saved.read_bytes()[:4] == b"%PDF"

    html_link = page.locator('[data-hook="subject-report-html"]')
    expect(html_link).to_have_attribute("href", f"/api/v1/subjects/{subject['id']}/report.html")
    page.goto(f"/api/v1/subjects/{subject['id']}/report.html")  # same tab: the page is watched
    expect(page.locator('[data-hook="report-subject"]')).to_have_text(str(subject["code"]))
    expect(page.locator('[data-hook="report-accuracy"]')).to_be_visible()
    assert page.locator("svg").count() >= 2
    # the demo's finished run: its candidate proven on the trial it did not train on
    expect(page.locator('[data-hook="report-runs"] tbody tr')).to_have_count(1)
    expect(page.locator('[data-hook="report-live-verdict"]').first).to_contain_text("sign")
    screenshot(page, "report-html", docs=True)

    runs_page = _page_with(saved, "6. Personalization runs")
    for name, number in (("report-pdf-page1", 1), ("report-pdf-runs", runs_page)):
        target = SCREENSHOTS / f"{name}.png"
        if _page_png(saved, target, number) and os.environ.get("EXOTUNE_UPDATE_SCREENSHOTS") == "1":
            DOC_SCREENSHOTS.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(target, DOC_SCREENSHOTS / target.name)
