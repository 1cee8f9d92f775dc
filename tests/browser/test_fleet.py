"""The fleet pages: subjects list and creation, devices (tokens shown once), the audit log."""

from __future__ import annotations

import json
import re
import time

from playwright.sync_api import Page, expect

from .conftest import DemoServer, allow_console_errors, login, screenshot

SIM_CODES = ["SIM-001", "SIM-002", "SIM-003", "SIM-004"]


def sel(name: str, **data: str) -> str:
    """A CSS selector for data-hook=name with optional data-* attributes."""
    extra = "".join(f'[data-{k.replace("_", "-")}="{v}"]' for k, v in data.items())
    return f'[data-hook="{name}"]{extra}'


def wait_for_demo_proposal(server: DemoServer, code: str = "SIM-004") -> int:
    """Wait until the demo's queued BO job (its first) has finished (it runs after start);
    return the subject's proposed sets then (the job's and its finished run's candidates)."""
    deadline = time.monotonic() + 120
    with server.client("clinician") as client:
        while True:
            (subject,) = client.get("/subjects", params={"q": code}).raise_for_status().json()
            jobs = client.get(f"/subjects/{subject['id']}/tuning-jobs").raise_for_status().json()
            first = min(jobs, key=lambda job: job["id"])
            if first["status"] == "succeeded":
                return int(subject["proposed_count"])
            assert time.monotonic() < deadline, f"the demo BO job did not finish in 120 s: {first}"
            time.sleep(0.5)


def test_clinician_searches_and_creates_subjects(page: Page, demo_server: DemoServer) -> None:
    proposed = wait_for_demo_proposal(demo_server)
    assert proposed >= 2  # the BO job's set and the finished run's candidate
    login(page, demo_server, "clinician")
    expect(page.locator('main[data-ready="subjects"]')).to_be_visible()
    rows = page.locator(sel("subjects-row"))
    expect(rows).to_have_count(4)
    for code in SIM_CODES:
        expect(page.locator(sel("subjects-row", code=code))).to_be_visible()
    header = page.locator(f"{sel('subjects-table')} thead")
    for column in ("Code", "Exoskeleton", "Last trial", "Trials", "Thresholds", "Accuracy"):
        expect(header).to_contain_text(column)
    first = page.locator(sel("subjects-row", code="SIM-001"))
    expect(first).to_contain_text("eWalk")
    # One accuracy (issue 20 #5): what the device runs over every labelled trial, as the API says.
    listed = demo_server.client("clinician").get(
        "/subjects", params={"q": "SIM-001", "accuracy": True}
    )
    listed = listed.json()
    accuracy = listed[0]["accuracy"]
    assert (accuracy["set"], accuracy["trials"]) == ("table_i", 5)
    switches = accuracy["false_switches"]
    expect(first.locator(sel("subjects-accuracy"))).to_have_text(
        f"{accuracy['accuracy']:.1f} % ({accuracy['detected']}/{accuracy['labelled']}) · "
        f"{switches} false switch{'' if switches == 1 else 'es'} · "
        f"{accuracy['wrong_mode_s']:.1f} s ({accuracy['wrong_mode_pct']:.1f} %) in a wrong mode"
    )
    expect(first.locator(sel("subjects-accuracy-basis"))).to_have_text(
        "Table I defaults over 5 labelled trials"
    )
    expect(first).to_contain_text("5 (5 labelled)")
    expect(first).to_contain_text("Table I defaults")
    outlier = page.locator(sel("subjects-row", code="SIM-004"))
    expect(outlier).to_contain_text(f"{proposed} proposals awaiting approval")
    link = first.locator(sel("subjects-code-link"))
    expect(link).to_have_attribute("href", re.compile(r"^#/subjects/\d+$"))

    # Search narrows as one types; the address keeps it, so a reload shows the same list.
    page.locator(sel("subjects-search")).fill("004")
    expect(rows).to_have_count(1)
    expect(rows.first).to_have_attribute("data-code", "SIM-004")
    expect(page).to_have_url(re.compile(r"#/subjects\?q=004$"))
    page.reload()
    expect(page.locator('main[data-ready="subjects"]')).to_be_visible()
    expect(page.locator(sel("subjects-search"))).to_have_value("004")
    expect(rows).to_have_count(1)
    page.locator(sel("subjects-search")).fill("no-such-code")
    expect(page.locator(sel("empty"))).to_contain_text("No subject matches")
    page.locator(sel("subjects-clear-search")).click()
    expect(rows).to_have_count(4)

    # Create a subject: it appears in the list, with a way to start a live session.
    page.locator(sel("subjects-create-code")).fill("S-TEST-1")
    page.locator(sel("subjects-create-model")).select_option("ewalk")
    page.locator(sel("subjects-create-height")).fill("172")
    page.locator(sel("subjects-create-submit")).click()
    created = page.locator(sel("subjects-row", code="S-TEST-1"))
    expect(created).to_be_visible()
    expect(created).to_contain_text("never")
    subject_id = created.get_attribute("data-subject-id")
    expect(page.locator(sel("subjects-start-live"))).to_have_attribute(
        "href", f"#/live?subject={subject_id}"
    )
    expect(rows).to_have_count(5)
    screenshot(page, "subjects", docs=True)

    # The same code again: the server's 409 sentence, inline.
    allow_console_errors(page, "409")
    page.locator(sel("subjects-create-code")).fill("S-TEST-1")
    page.locator(sel("subjects-create-submit")).click()
    error = page.locator(sel("subjects-create-error"))
    expect(error).to_have_text("A subject with the code 'S-TEST-1' already exists.")
    expect(page.locator(sel("subjects-create-code"))).to_have_attribute("aria-invalid", "true")

    # A name is refused before it reaches the server.
    posts: list[str] = []
    page.on("request", lambda r: posts.append(r.url) if r.method == "POST" else None)
    page.locator(sel("subjects-create-code")).fill("Jane Doe")
    page.locator(sel("subjects-create-submit")).click()
    expect(error).to_contain_text("never a name")
    assert posts == []
    expect(rows).to_have_count(5)


def test_observer_sees_no_create_form_and_no_audit_log(page: Page, demo_server: DemoServer) -> None:
    login(page, demo_server, "observer")
    expect(page.locator(sel("subjects-row")).first).to_be_visible()
    expect(page.locator(sel("subjects-create-form"))).to_have_count(0)
    expect(page.locator(sel("subjects-create-readonly"))).to_contain_text(
        "a clinician or admin creates subjects"
    )
    page.goto("/#/devices")
    expect(page.locator('main[data-ready="devices"]')).to_be_visible()
    expect(page.locator(sel("devices-register-form"))).to_have_count(0)
    expect(page.locator(sel("devices-rotate"))).to_have_count(0)
    expect(page.locator(sel("devices-admin-only"))).to_be_visible()
    page.goto("/#/audit")
    expect(page.locator("main h1")).to_have_text("Not available for your role")


def test_admin_lists_devices_and_registers_one(page: Page, demo_server: DemoServer) -> None:
    page.context.grant_permissions(["clipboard-read", "clipboard-write"])
    login(page, demo_server, "admin")
    page.goto("/#/devices")
    expect(page.locator('main[data-ready="devices"]')).to_be_visible()
    header = page.locator(f"{sel('devices-table')} thead")
    expect(header).to_contain_text("desired → applied")
    # The demo leaves EXO-DEMO-1 free and EXO-DEMO-2 on its personalization run's session.
    for serial, subject in (("EXO-DEMO-1", "no open session"), ("EXO-DEMO-2", "SIM-004")):
        row = page.locator(sel("devices-row", serial=serial))
        expect(row.locator(sel("devices-desired"))).to_be_visible()
        expect(row.locator(sel("devices-applied"))).to_be_visible()
        # Offline: in sync as last reported, or waiting (never "out of sync": that is online only).
        expect(row.locator(sel("devices-sync"))).to_have_attribute(
            "data-sync", re.compile(r"^(in-sync|offline|never-seen)$")
        )
        expect(row.locator(sel("devices-online"))).to_contain_text("offline")
        expect(row.locator(sel("devices-subject"))).to_contain_text(subject)
    expect(page.locator(sel("devices-updated"))).to_have_text(re.compile(r"^updated \d+ s ago$"))
    # The list refreshes by itself while the page is open.
    with page.expect_request(lambda r: r.url.endswith("/api/v1/devices"), timeout=9_000):
        pass

    page.locator(sel("devices-register-serial")).fill("EXO-TEST-9")
    page.locator(sel("devices-register-model")).select_option("autonomyo")
    page.locator(sel("devices-register-submit")).click()
    dialog = page.locator(sel("devices-token-dialog"))
    expect(dialog).to_be_visible()
    expect(dialog).to_contain_text("this token is shown only now", ignore_case=True)
    token = page.locator(sel("devices-token-value")).input_value()
    assert len(token) >= 20
    screenshot(page, "devices-token", full_page=False)
    page.locator(sel("devices-token-copy")).click()
    expect(page.locator(sel("devices-token-copy-status"))).to_have_text("Copied to the clipboard.")
    assert page.evaluate("navigator.clipboard.readText()") == token
    page.locator(sel("devices-token-close")).click()
    expect(dialog).to_be_hidden()
    new_row = page.locator(sel("devices-row", serial="EXO-TEST-9"))
    expect(new_row).to_be_visible()
    expect(new_row).to_contain_text("Autonomyo")
    expect(new_row).to_contain_text("never seen")
    expect(new_row.locator(sel("devices-sync"))).to_have_text("○ never connected")
    expect(new_row.locator(sel("devices-sync"))).to_have_attribute("data-sync", "never-seen")

    # Rotating asks first, then shows a new token the same way.
    new_row.locator(sel("devices-rotate")).click()
    expect(page.locator(sel("devices-rotate-dialog"))).to_be_visible()
    page.locator(sel("devices-rotate-confirm")).click()
    expect(dialog).to_be_visible()
    expect(page.locator(sel("devices-token-value"))).not_to_have_value(token)
    page.locator(sel("devices-token-close")).click()
    expect(dialog).to_be_hidden()
    screenshot(page, "devices", docs=True)


VERIFY_TIMEOUT_MS = 30_000


def test_admin_reads_and_filters_the_audit_log(page: Page, demo_server: DemoServer) -> None:
    login(page, demo_server, "admin")
    page.goto("/#/audit")
    expect(page.locator('main[data-ready="audit"]')).to_be_visible()
    # Verifying walks the whole chain: beside another worker's tests it can take over 5 s.
    expect(page.locator(sel("audit-verify-status"))).to_contain_text(
        re.compile(r"Chain verified: \d+ entries intact"), timeout=VERIFY_TIMEOUT_MS
    )
    rows = page.locator(sel("audit-row"))
    expect(rows.first).to_be_visible()
    total = rows.count()
    assert total > 4

    # The actions are a list of those the log holds, each with its number of entries.
    expect(
        page.locator(sel("audit-filter-action") + ' option[value="subject.created"]')
    ).to_have_text(re.compile(r"^subject\.created \(\d+\)$"))
    page.locator(sel("audit-filter-action")).select_option("subject.created")
    page.locator(sel("audit-filter-apply")).click()
    expect(page).to_have_url(re.compile(r"#/audit\?action=subject\.created$"))
    filtered = page.locator(sel("audit-row", action="subject.created"))
    expect(filtered.first).to_be_visible()
    expect(page.locator(sel("audit-row") + ':not([data-action="subject.created"])')).to_have_count(
        0
    )
    assert filtered.count() < total
    # Each entry names its subject (a code, linked to its page) and links to its own page.
    subject = filtered.first.locator(sel("audit-subject"))
    # (the newest: a demo subject, or one another test of this module created before)
    expect(subject).to_have_text(re.compile(r"^(SIM-\d{3}|S-TEST-\d+)$"))
    expect(subject).to_have_attribute("href", re.compile(r"^#/subjects/\d+$"))
    expect(filtered.first.locator(sel("audit-entity"))).to_have_attribute(
        "href", re.compile(r"^#/subjects/\d+$")
    )
    first = rows.first
    first.locator(sel("audit-diff-summary")).click()
    expect(first.locator(sel("audit-diff-table"))).to_contain_text("code")

    page.locator(sel("audit-verify-again")).click()
    expect(page.locator(sel("audit-verify-ok"))).to_be_visible(timeout=VERIFY_TIMEOUT_MS)
    page.locator(sel("audit-filter-clear")).click()
    expect(rows).to_have_count(total)

    # Paging: 40 a page, then "Load more" appends the older ones.
    assert total == 40
    page.locator(sel("audit-load-more")).click()
    expect(page.locator(sel("audit-count"))).not_to_contain_text("Showing 40 ")
    ids = [int(i) for i in rows.evaluate_all("rows => rows.map(r => r.dataset.entryId)")]
    assert len(ids) > 40
    assert ids == sorted(set(ids), reverse=True)
    expect(page.locator(sel("audit-load-more"))).to_be_hidden()
    expect(page.locator(sel("audit-end"))).to_have_text("End of the log.")
    page.locator(sel("audit-row", action="tuning_job.succeeded")).first.locator(
        sel("audit-diff-summary")
    ).click()
    page.evaluate("window.scrollTo(0, 0)")
    screenshot(page, "audit", docs=True, full_page=False)


def _local_day(page: Page, days: int = 0) -> str:
    """Today (+ ``days``) in the browser's zone, as the date inputs take it: YYYY-MM-DD."""
    return str(
        page.evaluate(
            "days => { const d = new Date(); d.setDate(d.getDate() + days); "
            "const p = (n) => String(n).padStart(2, '0'); "
            "return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())}`; }",
            days,
        )
    )


def test_audit_log_folds_logins_and_filters_by_date(page: Page, demo_server: DemoServer) -> None:
    wait_for_demo_proposal(demo_server)
    for _ in range(3):  # consecutive logins, newest in the log
        demo_server.client("admin").close()
    login(page, demo_server, "admin")
    page.goto("/#/audit")
    expect(page.locator('main[data-ready="audit"]')).to_be_visible()
    rows = page.locator(sel("audit-row"))
    expect(rows.first).to_be_visible()
    # Routine logins are hidden: what the proposals and approvals did comes first.
    expect(page.locator(sel("audit-count"))).to_contain_text("routine logins hidden")
    expect(page.locator(sel("audit-row", action="auth.login"))).to_have_count(0)
    proposed = page.locator(sel("audit-row", action="threshold_set.proposed")).first
    expect(proposed.locator(sel("audit-entity"))).to_have_attribute(
        "href", re.compile(r"^#/jobs/\d+$")
    )
    expect(proposed.locator(sel("audit-subject"))).to_have_text("SIM-004")

    # Shown, consecutive logins fold into one row that opens on a click.
    page.locator(sel("audit-show-logins")).check()
    expect(page).to_have_url(re.compile(r"#/audit\?logins=1$"))
    fold = page.locator(sel("audit-fold")).first
    expect(fold).to_be_visible()
    assert int(fold.get_attribute("data-count") or 0) >= 4
    expect(fold.locator(sel("audit-fold-summary"))).to_contain_text(
        re.compile(r"^\d+ logins by admin@demo\.exotune\.invalid")
    )
    login_rows = page.locator(sel("audit-row", action="auth.login"))
    expect(login_rows.first).to_be_hidden()
    fold.locator(sel("audit-fold-toggle")).click()
    expect(login_rows.first).to_be_visible()
    expect(fold.locator(sel("audit-fold-toggle"))).to_have_attribute("aria-expanded", "true")
    page.locator(sel("audit-show-logins")).uncheck()
    expect(page.locator(sel("audit-fold"))).to_have_count(0)

    # A date range: today holds every entry, the day before none.
    today, yesterday = _local_day(page), _local_day(page, -1)
    page.locator(sel("audit-filter-from")).fill(today)
    page.locator(sel("audit-filter-to")).fill(today)
    page.locator(sel("audit-filter-apply")).click()
    expect(page).to_have_url(re.compile(rf"#/audit\?from={today}&to={today}$"))
    expect(rows.first).to_be_visible()
    href = page.locator(sel("audit-export-jsonl")).get_attribute("href") or ""
    assert "from=" in href
    assert "include_logins=false" in href
    exported = page.request.get(href)
    assert exported.ok
    lines = [json.loads(line) for line in exported.text().splitlines()]
    assert lines
    assert lines == sorted(lines, key=lambda e: e["id"])  # chain order, oldest first
    assert {e["action"] for e in lines}.isdisjoint({"auth.login", "auth.logout"})
    assert all(len(e["hash"]) == 64 and len(e["prev_hash"]) == 64 for e in lines)
    page.locator(sel("audit-filter-from")).fill(yesterday)
    page.locator(sel("audit-filter-to")).fill(yesterday)
    page.locator(sel("audit-filter-apply")).click()
    expect(page.locator(sel("audit-list")).locator(sel("empty"))).to_contain_text(
        "No audit entries match these filters"
    )
    # A range that ends before it starts is refused before anything is sent.
    page.locator(sel("audit-filter-from")).fill(today)
    page.locator(sel("audit-filter-apply")).click()
    expect(page.locator(sel("audit-filter-error"))).to_contain_text("ends before it starts")
    expect(page).to_have_url(re.compile(rf"#/audit\?from={yesterday}&to={yesterday}$"))
    page.locator(sel("audit-filter-clear")).click()
    expect(rows.first).to_be_visible()
    expect(page.locator(sel("audit-filter-error"))).to_be_empty()
