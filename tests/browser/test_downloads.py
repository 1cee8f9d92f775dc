"""Downloads a researcher takes from the dashboard: a trial as exotune CSV and as Parquet from
the trial page, the cohort CSV from the subjects page (docs/export.md)."""

from __future__ import annotations

import csv
import io

from playwright.sync_api import Page, expect

from exotune.core.trialio import parse_trial
from exotune.interchange.parquet import read_parquet_trial

from .conftest import SCREENSHOTS, DemoServer, login, screenshot

TIMEOUT_MS = 60_000


def test_a_trial_and_the_cohort_download_from_their_pages(
    page: Page, demo_server: DemoServer
) -> None:
    with demo_server.client("clinician") as client:
        subject = client.get("/subjects").json()[0]
        trial = next(t for t in client.get(f"/subjects/{subject['id']}/trials").json()
                     if t["sample_count"] > 0)  # fmt: skip
    login(page, demo_server, "observer")
    page.goto(f"/#/trials/{trial['id']}")
    expect(page.locator('main[data-ready="trial"]')).to_be_attached(timeout=TIMEOUT_MS)
    expect(page.locator('[data-hook="trial-downloads"]')).to_be_visible()
    screenshot(page, "trial-downloads", full_page=False)

    with page.expect_download(timeout=TIMEOUT_MS) as info:
        page.locator('[data-hook="trial-export-csv"]').click()
    assert info.value.failure() is None
    assert info.value.suggested_filename.startswith(f"{subject['code']}_")
    saved = SCREENSHOTS / info.value.suggested_filename
    info.value.save_as(saved)
    from_csv = parse_trial(saved.read_text(), name=saved.name)
    assert from_csv.subject == subject["code"]
    assert len(from_csv) == trial["sample_count"]

    with page.expect_download(timeout=TIMEOUT_MS) as info:
        page.locator('[data-hook="trial-export-parquet"]').click()
    assert info.value.suggested_filename.endswith(".parquet")
    saved = SCREENSHOTS / info.value.suggested_filename
    info.value.save_as(saved)
    from_parquet = read_parquet_trial(saved.read_bytes(), saved.name)
    assert from_parquet.subject == subject["code"]
    assert len(from_parquet) == trial["sample_count"]

    page.goto("/#/subjects")
    expect(page.locator('main[data-ready="subjects"]')).to_be_visible()
    with page.expect_download(timeout=TIMEOUT_MS) as info:
        page.locator('[data-hook="subjects-cohort-csv"]').click()
    saved = SCREENSHOTS / info.value.suggested_filename
    info.value.save_as(saved)
    rows = list(csv.DictReader(io.StringIO(saved.read_text())))
    assert {row["subject"] for row in rows} >= {subject["code"]}
    assert {row["transition"] for row in rows} == {"W-S", "S-W", "W-SA", "SA-W", "W-SD", "SD-W"}
