"""The tuning jobs page (``#/jobs``, issue 20 "compare runs") against a real demo server.

Every subject's jobs newest first with their verdict and before → after figures; narrowed by
subject, method and status through the address; two to four ticked jobs compared side by side
(thresholds proposed, verdict, accuracy, false switches, wrong-mode time), kept through a reload.
"""

from __future__ import annotations

import re
import time
from typing import Any

from playwright.sync_api import Page, expect

from .conftest import DemoServer, login, screenshot

FINISHED = ("succeeded", "failed", "cancelled")


def hook(page: Page, name: str) -> Any:
    return page.locator(f'[data-hook="{name}"]')


def finished_jobs(server: DemoServer) -> list[dict[str, Any]]:
    """The demo's jobs and one SBA job of SIM-001 started here, once all have finished."""
    with server.client("clinician") as client:
        subject = next(s for s in client.get("/subjects").json() if s["code"] == "SIM-001")
        started = client.post(
            f"/subjects/{subject['id']}/tuning-jobs", json={"method": "sba", "pair": "W-SA/SA-W"}
        )
        assert started.status_code == 202, started.text
        deadline = time.monotonic() + 180
        while True:
            jobs: list[dict[str, Any]] = client.get("/tuning-jobs").raise_for_status().json()
            if all(j["status"] in FINISHED for j in jobs):
                return jobs
            assert time.monotonic() < deadline, [(j["id"], j["status"]) for j in jobs]
            time.sleep(0.5)


def test_an_observer_lists_filters_and_compares_jobs_across_subjects(
    page: Page, demo_server: DemoServer
) -> None:
    jobs = finished_jobs(demo_server)
    assert len(jobs) >= 5  # the demo's BO job, its run's three steps, the SBA job above
    login(page, demo_server, "observer")
    hook(page, "nav-jobs").click()
    expect(page.locator('main[data-ready="jobs"]')).to_be_visible()
    rows = hook(page, "jobs-row")
    expect(rows).to_have_count(len(jobs))
    assert [int(x) for x in rows.evaluate_all("rs => rs.map(r => r.dataset.jobId)")] == [
        j["id"] for j in jobs
    ]
    newest = rows.first
    expect(newest).to_have_attribute("data-subject", "SIM-001")
    expect(newest).to_have_attribute("data-method", "sba")
    bo = next(j for j in jobs if j["method"] == "bo" and j["result"])
    row = page.locator(f'[data-hook="jobs-row"][data-job-id="{bo["id"]}"]')
    before, after = bo["result"]["before"], bo["result"]["after"]
    expect(row).to_contain_text(
        f"{before['false_switches']['count']} → {after['false_switches']['count']}"
    )
    expect(row).to_contain_text("offered" if bo["result"]["proof"]["offered"] else "not offered")

    # Narrowed by method, then by subject: the address holds the filters.
    hook(page, "jobs-filter-method").select_option("bo")
    expect(page).to_have_url(re.compile(r"#/jobs\?method=bo$"))
    expect(page.locator('main[data-ready="jobs"]')).to_be_visible()
    expect(rows).to_have_count(sum(j["method"] == "bo" for j in jobs))
    expect(page.locator('[data-hook="jobs-row"]:not([data-method="bo"])')).to_have_count(0)
    sim1 = next(j["subject_id"] for j in jobs if j["subject_code"] == "SIM-001")
    hook(page, "jobs-filter-subject").select_option(str(sim1))
    expect(hook(page, "empty")).to_contain_text("No tuning jobs match")
    hook(page, "jobs-filter-method").select_option("")
    expect(rows).to_have_count(1)
    hook(page, "jobs-filter-subject").select_option("")
    expect(rows).to_have_count(len(jobs))

    # Two ticked: side by side, with the thresholds each proposes; kept through a reload.
    expect(hook(page, "jobs-compare-none")).to_be_visible()
    sba = next(j for j in jobs if j["method"] == "sba")
    for job in (bo, sba):
        page.locator(f'[data-hook="jobs-row"][data-job-id="{job["id"]}"]').locator(
            '[data-hook="jobs-compare-pick"]'
        ).check()
    compare = hook(page, "jobs-compare-table")
    expect(compare.locator("thead th")).to_have_count(3)
    expect(page).to_have_url(re.compile(rf"compare={bo['id']},{sba['id']}$"))
    for job in (bo, sba):
        proposed = job["result"]["thresholds"]["thresholds"]["W-SA"]
        cell = compare.locator(f'tr[data-row="W-SA proposed"] td[data-job-id="{job["id"]}"]')
        expect(cell).to_have_text(f"{proposed:.2f} deg")
    verdicts = compare.locator('[data-hook="jobs-compare-verdict"]')
    expect(verdicts).to_have_count(2)
    screenshot(page, "jobs-compare", docs=True)
    page.reload()
    expect(page.locator('main[data-ready="jobs"]')).to_be_visible()
    expect(hook(page, "jobs-compare-table").locator("thead th")).to_have_count(3)
    page.locator(f'[data-hook="jobs-row"][data-job-id="{sba["id"]}"]').locator(
        '[data-hook="jobs-compare-pick"]'
    ).uncheck()
    expect(hook(page, "jobs-compare-none")).to_be_visible()
    expect(page).to_have_url(re.compile(rf"compare={bo['id']}$"))
