"""Subject and job pages: trials and history, a BO job from the form, approval and rejection.

The tests run in file order against one demo server: the BO job run from the form proposes
version 2 of the outlier subject, which is approved; the demo's own proposal (version 1)
is then looked at by an observer and rejected by the clinician.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, replace
from typing import Any

import pytest
from playwright.sync_api import Page, expect
from sqlalchemy import create_engine, func, select
from sqlalchemy.orm import Session

from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial
from exotune.server.db.models import ThresholdSetRow, TuningJobRow

from .conftest import (
    BusyJobQueue,
    DemoServer,
    allow_console_errors,
    login,
    screenshot,
    watch_job,
)

TIMEOUT_MS = 30_000


@dataclass(frozen=True)
class Seeded:
    """The demo's outlier subject and the threshold set its BO job proposed."""

    subject_id: int
    subject_code: str
    set_id: int
    job_id: int
    trial_count: int


@pytest.fixture(scope="module")
def seeded(demo_server: DemoServer) -> Seeded:
    """Wait for the demo's BO job to propose its set (it runs when the server starts)."""
    deadline = time.monotonic() + 60
    with demo_server.client("clinician") as client:
        while True:
            for subject in client.get("/subjects").json():
                sets = client.get(f"/subjects/{subject['id']}/threshold-sets").json()
                for row in sets:
                    if row["status"] == "proposed" and row["tuning_job_id"] is not None:
                        trials = client.get(f"/subjects/{subject['id']}/trials").json()
                        return Seeded(
                            subject["id"],
                            subject["code"],
                            row["id"],
                            row["tuning_job_id"],
                            len(trials),
                        )
            assert time.monotonic() < deadline, "the demo's BO job proposed no threshold set"
            time.sleep(0.5)


def test_subject_page_shows_trials_history_and_plots(
    page: Page, demo_server: DemoServer, seeded: Seeded
) -> None:
    login(page, demo_server, "clinician")
    page.goto(f"/#/subjects/{seeded.subject_id}")
    expect(page.locator('main[data-ready="subject"]')).to_be_attached()
    expect(page.locator('[data-hook="subject-code"]')).to_have_text(seeded.subject_code)
    rows = page.locator('[data-hook="subject-trials"] tbody tr')
    expect(rows).to_have_count(seeded.trial_count)
    first = rows.first
    expect(first.locator('[data-hook="subject-trial-link"]')).to_have_attribute(
        "href", f"#/trials/{first.get_attribute('data-trial-id')}"
    )
    proposed = page.locator(f'[data-hook="subject-set-row"][data-set-id="{seeded.set_id}"]')
    expect(proposed).to_have_attribute("data-status", "proposed")
    expect(proposed.locator('[data-hook="subject-set-job"]')).to_have_attribute(
        "href", f"#/jobs/{seeded.job_id}"
    )
    expect(page.locator('[data-hook="subject-approved-none"]')).to_be_visible()
    expect(
        page.locator(f'[data-hook="subject-jobs"] tr[data-job-id="{seeded.job_id}"]')
    ).to_be_visible()
    expect(page.locator('[data-hook="subject-live-link"]')).to_have_attribute(
        "href", f"#/live?subject={seeded.subject_id}"
    )
    for name in ("subject-history-plot", "subject-icf-plot"):
        expect(page.locator(f'[data-hook="{name}"]')).to_have_attribute(
            "data-drawn", "true", timeout=TIMEOUT_MS
        )
    expect(page.locator('[data-hook="tune-form"]')).to_be_visible()
    screenshot(page, "subject", docs=True)


def test_bo_job_from_the_form_runs_and_its_set_is_approved_with_a_signature(
    page: Page, demo_server: DemoServer, seeded: Seeded
) -> None:
    allow_console_errors(page, "403")  # the wrong password, provoked below
    login(page, demo_server, "clinician")
    page.goto(f"/#/subjects/{seeded.subject_id}")
    expect(page.locator('[data-hook="tune-form"]')).to_be_visible()
    page.locator('[data-hook="tune-method-bo"]').check()
    page.locator('[data-hook="tune-pair"]').select_option("W-SA/SA-W")
    page.locator('[data-hook="tune-iterations"]').fill("8")
    page.locator('[data-hook="tune-seed"]').fill("3")
    # Another job holds the one job slot: the page opens on a queued job and must follow it
    # through running to the result by the job's events alone.
    with demo_server.client("clinician") as client:
        other = next(s for s in client.get("/subjects").json() if s["id"] != seeded.subject_id)
    with BusyJobQueue(demo_server, other["id"]) as busy:
        watch = watch_job(page)
        page.locator('[data-hook="tune-run"]').click()

        expect(page).to_have_url(re.compile(r"#/jobs/\d+$"), timeout=TIMEOUT_MS)
        job_id = int(page.url.rsplit("/", 1)[1])
        expect(page.locator('[data-hook="job-status"]')).to_have_text("queued")
        expect(page.locator('[data-hook="job-progress-text"]')).to_contain_text(
            "waiting for the job"
        )

        # In a second tab the clinician watches the long job's progress move, and cancels it.
        tab = page.context.new_page()
        tab_watch = watch_job(tab)
        tab.goto(f"/#/jobs/{busy.job_id}")
        deadline = time.monotonic() + TIMEOUT_MS / 1000
        while len(set(tab_watch.progress)) < 3:
            assert time.monotonic() < deadline, tab_watch
            tab.wait_for_timeout(100)
        assert [int(v) for v in tab_watch.progress] == sorted(int(v) for v in tab_watch.progress)
        tab.locator('[data-hook="job-cancel"]').click()
        expect(tab.locator('[data-hook="job-page"]')).to_have_attribute(
            "data-job-status", "cancelled", timeout=TIMEOUT_MS
        )
        expect(tab.locator('[data-hook="job-cancelled"]')).to_be_visible()
        tab.close()

    # The job queued in the first tab now runs; its page turns to the result on its own.
    job_page = page.locator('[data-hook="job-page"]')
    expect(job_page).to_have_attribute("data-job-status", "succeeded", timeout=TIMEOUT_MS)
    assert watch.statuses[0] == "queued", watch
    assert watch.statuses[-1] == "succeeded", watch
    assert watch.progress[-1] == "8", watch
    assert page.locator('[data-hook="job-progress"]').evaluate("el => el.max") == 8
    expect(page.locator('[data-hook="job-progress-text"]')).to_contain_text("8 of 8")
    for name in ("job-surrogate-plot", "job-accuracy-plot", "job-convergence-plot", "job-icf-plot"):
        expect(page.locator(f'[data-hook="{name}"]')).to_have_attribute(
            "data-drawn", "true", timeout=TIMEOUT_MS
        )
    expect(page.locator('[data-hook="job-accuracy-table"] tbody tr')).to_have_count(7)
    changed = page.locator('[data-hook="job-diff"] tbody tr[data-changed="true"]')
    expect(changed.first).to_contain_text("changed")
    expect(page.locator('[data-hook="job-diff"] tr[data-transition="W-S"]')).to_contain_text(
        "unchanged"
    )
    screenshot(page, "job-result", docs=True)

    with demo_server.client("clinician") as client:
        job = client.get(f"/tuning-jobs/{job_id}").json()
        assert job["status"] == "succeeded"
        assert job["params"]["iterations"] == 8
        sets = client.get(f"/subjects/{seeded.subject_id}/threshold-sets").json()
        (mine,) = [s for s in sets if s["tuning_job_id"] == job_id]
        assert mine["status"] == "proposed"
        me = client.get("/auth/me").json()

    page.locator('[data-hook="job-approve"]').click()
    dialog = page.locator('[data-hook="approve-dialog"]')
    expect(dialog).to_be_visible()
    expect(page.locator('[data-hook="approve-meaning"]')).to_have_value("approved for use")
    page.locator('[data-hook="approve-password"]').fill("not my password")
    screenshot(page, "approve-dialog", docs=True, full_page=False)
    page.locator('[data-hook="approve-submit"]').click()
    expect(page.locator('[data-hook="approve-error"]')).to_contain_text("password is not correct")
    expect(dialog).to_be_visible()

    meaning = "approved for a supervised trial"  # one of the list (issue 17)
    page.locator('[data-hook="approve-password"]').fill(demo_server.accounts["clinician"].password)
    page.locator('[data-hook="approve-meaning"]').select_option(meaning)
    page.locator('[data-hook="approve-submit"]').click()
    expect(dialog).to_have_count(0)
    expect(page.locator('[data-hook="job-set-status"]')).to_have_text("approved")
    decision = page.locator('[data-hook="job-decision"]')
    expect(decision).to_contain_text(demo_server.accounts["clinician"].email)
    expect(decision).to_contain_text(meaning)
    expect(page.locator('[data-hook="job-approve"]')).to_have_count(0)

    with demo_server.client("clinician") as client:
        sets = client.get(f"/subjects/{seeded.subject_id}/threshold-sets").json()
    (mine,) = [s for s in sets if s["tuning_job_id"] == job_id]
    assert mine["status"] == "approved"
    assert mine["decided_by"] == me["id"]
    assert mine["meaning"] == meaning
    with demo_server.client("admin") as admin:
        entries = admin.get(
            "/audit",
            params={
                "action": "threshold_set.approved",
                "entity_type": "threshold_set",
                "entity_id": str(mine["id"]),
            },
        ).json()
        refused = admin.get(
            "/audit",
            params={"action": "threshold_set.approval_refused", "entity_id": str(mine["id"])},
        ).json()
    assert [e["actor"] for e in entries] == [demo_server.accounts["clinician"].email]
    assert entries[0]["after"]["decision_meaning"] == meaning
    assert len(refused) == 1


def test_observer_sees_results_but_cannot_decide(
    page: Page, demo_server: DemoServer, seeded: Seeded
) -> None:
    login(page, demo_server, "observer")
    page.goto(f"/#/jobs/{seeded.job_id}")
    expect(page.locator('[data-hook="job-page"]')).to_have_attribute("data-job-status", "succeeded")
    expect(page.locator('[data-hook="job-set"]')).to_have_attribute("data-status", "proposed")
    expect(page.locator('[data-hook="job-diff"]')).to_be_visible()
    expect(page.locator('[data-hook="job-accuracy-plot"]')).to_have_attribute(
        "data-drawn", "true", timeout=TIMEOUT_MS
    )
    expect(page.locator('[data-hook="job-observer-note"]')).to_be_visible()
    for name in ("job-approve", "job-reject", "job-cancel"):
        expect(page.locator(f'[data-hook="{name}"]')).to_have_count(0)

    page.goto(f"/#/subjects/{seeded.subject_id}")
    expect(page.locator('main[data-ready="subject"]')).to_be_attached()
    expect(page.locator('[data-hook="tune-observer-note"]')).to_be_visible()
    expect(page.locator('[data-hook="tune-form"]')).to_have_count(0)


# In a drawn plotly figure: each legend entry's marker (shape by its path's commands, fill)
# and those of every point its trace draws; the boxes of the texts that must not collide.
_LEGEND_VS_DRAWN = """(el) => {
  const shape = (path) => (path === null ? null  // a line's legend entry: no marker
    : `${(path.getAttribute("d") || "").replace(/[^A-Za-z]/g, "")} ${path.style.fill}`);
  const layers = [...el.querySelectorAll(".scatterlayer .trace, .barlayer .trace")];
  return [...el.querySelectorAll(".legend .traces")].map((item) => {
    const trace = item.__data__[0].trace;
    const layer = layers.find((g) => g.__data__[0].trace.index === trace.index);
    const drawn = layer ? [...layer.querySelectorAll(".points path, .point path")] : [];
    const legend = shape(item.querySelector(".legendpoints path"));
    return { name: trace.name, type: trace.type, legend, drawn: [...new Set(drawn.map(shape))] };
  });
}"""
_TEXT_BOXES = """(el) => {
  const box = (n) => { const r = n.getBoundingClientRect();
    return { text: n.textContent, left: r.left, right: r.right, top: r.top, bottom: r.bottom }; };
  return { svg: box(el.querySelector(".main-svg")),
    titles: [...el.querySelectorAll(".gtitle, .gtitle-subtitle")].map(box),
    annotations: [...el.querySelectorAll(".annotation-text")].map(box),
    bar_texts: [...el.querySelectorAll(".barlayer text.bartext")].filter((t) => t.textContent)
      .map(box) };
}"""
THRESHOLD_VALUE = re.compile(r"^-?[0-9.]+ deg(/s)?$")


def _overlap(a: dict[str, Any], b: dict[str, Any]) -> bool:
    return (
        a["left"] < b["right"]
        and b["left"] < a["right"]
        and a["top"] < b["bottom"]
        and (b["top"] < a["bottom"])
    )


def _inside(inner: dict[str, Any], outer: dict[str, Any]) -> bool:
    return (
        outer["left"] <= inner["left"]
        and inner["right"] <= outer["right"]
        and (outer["top"] <= inner["top"] and inner["bottom"] <= outer["bottom"])
    )


def test_result_plots_legends_match_what_is_drawn_and_no_text_collides(
    page: Page, demo_server: DemoServer, seeded: Seeded
) -> None:
    """Issue 20 #7, in a 1024 px window: the accuracy, surrogate and convergence legends show
    the colours and marker shapes drawn; no count, title or threshold value is cut or on
    another."""
    page.set_viewport_size({"width": 1024, "height": 900})
    login(page, demo_server, "clinician")
    page.goto(f"/#/jobs/{seeded.job_id}")
    plots = {}
    for name in ("job-surrogate-plot", "job-accuracy-plot", "job-icf-plot", "job-convergence-plot"):
        plots[name] = page.locator(f'[data-hook="{name}"]')
        expect(plots[name]).to_have_attribute("data-drawn", "true", timeout=TIMEOUT_MS)

    for name in ("job-accuracy-plot", "job-surrogate-plot", "job-convergence-plot"):
        entries = plots[name].evaluate(_LEGEND_VS_DRAWN)
        assert entries, name
        for entry in entries:
            if entry["legend"] is None:
                continue  # a line (best so far): no marker to match
            if entry["type"] == "bar":  # a bar's swatch is a square: its colour is the match
                assert {d.split(" ", 1)[1] for d in entry["drawn"]} == {
                    entry["legend"].split(" ", 1)[1]
                }, entry
            else:
                assert entry["drawn"] == [entry["legend"]], entry
    names = [e["name"] for e in plots["job-surrogate-plot"].evaluate(_LEGEND_VS_DRAWN)]
    assert "proposed thresholds" in names
    assert "lowest J of BO" in names

    for name in ("job-accuracy-plot", "job-convergence-plot"):  # the half-width panels
        boxes = plots[name].evaluate(_TEXT_BOXES)
        assert len(boxes["titles"]) == 2, boxes["titles"]  # a title and its subtitle
        for title in boxes["titles"]:
            assert _inside(title, boxes["svg"]), title  # not cut
    accuracy = plots["job-accuracy-plot"].evaluate(_TEXT_BOXES)
    counts = accuracy["bar_texts"]
    assert len(counts) >= 7
    for k, a in enumerate(counts):
        assert _inside(a, accuracy["svg"]), a
        for b in counts[k + 1 :]:
            assert not _overlap(a, b), (a, b)

    icf = plots["job-icf-plot"].evaluate(_TEXT_BOXES)
    values = [a for a in icf["annotations"] if THRESHOLD_VALUE.match(a["text"])]
    others = [a for a in icf["annotations"] if not THRESHOLD_VALUE.match(a["text"])]
    assert len(values) == 12, icf["annotations"]  # six thresholds of two sets, each written
    assert any("switches when" in a["text"] for a in others)
    for k, value in enumerate(values):
        assert _inside(value, icf["svg"]), value
        for other in others + values[k + 1 :]:
            assert not _overlap(value, other), (value, other)
    screenshot(page, "job-result-plots-1024")


def test_a_stale_job_says_so_in_the_approval_dialog_until_its_labels_are_back(
    page: Page, demo_server: DemoServer, seeded: Seeded
) -> None:
    """Issue 20 #4: the stale warning was not repeated where one signs, and stayed after the
    labels were moved back to where the job read them."""
    client = demo_server.client("clinician")
    job = client.get(f"/tuning-jobs/{seeded.job_id}").json()
    assert job["stale"] is False
    trial_id = int(next(iter(job["label_revisions"])))
    label = client.get(f"/trials/{trial_id}/labels").json()[1]
    moved = client.patch(f"/labels/{label['id']}", json={"t_s": label["pressed_t_s"] + 0.5})
    assert moved.status_code == 200, moved.text

    login(page, demo_server, "clinician")
    page.goto(f"/#/jobs/{seeded.job_id}")
    expect(page.locator('[data-hook="job-stale"]')).to_be_visible()
    page.locator('[data-hook="job-approve"]').click()
    dialog = page.locator('[data-hook="approve-dialog"]')
    expect(dialog.locator('[data-hook="approve-stale"]')).to_contain_text(
        "have changed since it ran"
    )
    screenshot(page, "job-approve-stale", element=dialog)
    dialog.locator('[data-hook="approve-cancel"]').click()
    expect(dialog).to_have_count(0)

    back = client.patch(f"/labels/{label['id']}", json={"t_s": label["pressed_t_s"]})
    assert back.status_code == 200, back.text
    page.reload()
    expect(page.locator('[data-hook="job-set"]')).to_have_attribute("data-status", "proposed")
    expect(page.locator('[data-hook="job-stale"]')).to_have_count(0)
    page.locator('[data-hook="job-approve"]').click()
    expect(dialog).to_be_visible()
    expect(dialog.locator('[data-hook="approve-stale"]')).to_have_count(0)
    dialog.locator('[data-hook="approve-cancel"]').click()


def test_clinician_rejects_a_proposed_set_with_a_reason(
    page: Page, demo_server: DemoServer, seeded: Seeded
) -> None:
    login(page, demo_server, "clinician")
    page.goto(f"/#/jobs/{seeded.job_id}")
    expect(page.locator('[data-hook="job-set"]')).to_have_attribute("data-status", "proposed")
    page.locator('[data-hook="job-reject"]').click()
    expect(page.locator('[data-hook="reject-dialog"]')).to_be_visible()
    page.locator('[data-hook="reject-submit"]').click()
    expect(page.locator('[data-hook="reject-error"]')).to_contain_text("reason")
    reason = "superseded by the approved run with seed 3"
    page.locator('[data-hook="reject-reason"]').fill(reason)
    page.locator('[data-hook="reject-submit"]').click()
    expect(page.locator('[data-hook="reject-dialog"]')).to_have_count(0)
    expect(page.locator('[data-hook="job-set-status"]')).to_have_text("rejected")
    expect(page.locator('[data-hook="job-decision"]')).to_contain_text(reason)

    with demo_server.client("clinician") as client:
        sets = client.get(f"/subjects/{seeded.subject_id}/threshold-sets").json()
    (row,) = [s for s in sets if s["id"] == seeded.set_id]
    assert row["status"] == "rejected"
    assert row["meaning"] == reason


def test_observer_sees_who_started_and_decided_by_email(
    page: Page, demo_server: DemoServer, seeded: Seeded
) -> None:
    """An observer cannot list users: the emails come with the sets and jobs themselves."""
    clinician = demo_server.accounts["clinician"].email
    with demo_server.client("clinician") as client:
        sets = client.get(f"/subjects/{seeded.subject_id}/threshold-sets").json()
    (approved,) = [s for s in sets if s["status"] == "approved"]
    login(page, demo_server, "observer")
    page.goto(f"/#/subjects/{seeded.subject_id}")
    expect(page.locator('main[data-ready="subject"]')).to_be_attached()
    for set_id in (approved["id"], seeded.set_id):  # approved and rejected by the clinician
        row = page.locator(f'[data-hook="subject-set-row"][data-set-id="{set_id}"]')
        expect(row).to_contain_text(clinician)
    expect(page.locator('[data-hook="subject-sets"]')).not_to_contain_text("user #")

    page.goto(f"/#/jobs/{approved['tuning_job_id']}")
    expect(page.locator('main[data-ready="job"]')).to_be_attached()
    expect(page.locator('[data-hook="job-created-by"]')).to_have_text(clinician)
    expect(page.locator('[data-hook="job-decision"]')).to_contain_text(f"Approved by {clinician}")


def test_all_pairs_job_from_the_form_tunes_the_three_and_shows_the_diff(
    page: Page, demo_server: DemoServer, seeded: Seeded
) -> None:
    with demo_server.client("clinician") as client:
        other = next(s for s in client.get("/subjects").json() if s["id"] != seeded.subject_id)
    login(page, demo_server, "clinician")
    page.goto(f"/#/subjects/{other['id']}")
    expect(page.locator('[data-hook="tune-form"]')).to_be_visible()
    page.locator('[data-hook="tune-method-bo"]').check()
    pair = page.locator('[data-hook="tune-pair"]')
    expect(pair.locator("option").last).to_have_text("All three pairs, one after another")
    pair.select_option("all")
    expect(page.locator('[data-hook="tune-pair-hint"]')).to_contain_text("each starting from")
    page.locator('[data-hook="tune-iterations"]').fill("4")
    page.locator('[data-hook="tune-run"]').click()

    expect(page).to_have_url(re.compile(r"#/jobs/\d+$"), timeout=TIMEOUT_MS)
    job_id = int(page.url.rsplit("/", 1)[1])
    expect(page.locator('[data-hook="job-page"]')).to_have_attribute(
        "data-job-status", "succeeded", timeout=TIMEOUT_MS
    )
    assert page.locator('[data-hook="job-progress"]').evaluate("el => el.max") == 12  # 3 × 4
    expect(page.locator('[data-hook="job-progress-text"]')).to_contain_text(
        "12 of 12 evaluations · now W-SD/SD-W (4 of 4)"
    )
    expect(page.locator("h1")).to_contain_text("all three pairs")  # the page says it in full
    rows = page.locator('[data-hook="job-pairs-table"] tbody tr')
    expect(rows).to_have_count(3)
    for k, name in enumerate(("W-S/S-W", "W-SA/SA-W", "W-SD/SD-W")):
        expect(rows.nth(k)).to_have_attribute("data-pair", name)
    # A typical subject: no pair is better on its unseen trials, so the set changes no threshold
    # and the job proposes none, saying why.
    expect(page.locator('[data-hook="job-set-none"]')).to_have_text(
        "No threshold set proposed: it changes no threshold."
    )
    expect(page.locator('[data-hook="job-verdict"]')).to_have_attribute("data-offered", "false")
    expect(page.locator('[data-hook="job-diff"]')).to_have_count(0)
    expect(page.locator('[data-hook="job-approve"]')).to_have_count(0)
    for name in ("job-surrogate-plot", "job-accuracy-plot", "job-convergence-plot"):
        expect(page.locator(f'[data-hook="{name}"]')).to_have_attribute(
            "data-drawn", "true", timeout=TIMEOUT_MS
        )
    screenshot(page, "job-result-all-pairs")

    with demo_server.client("clinician") as client:
        job = client.get(f"/tuning-jobs/{job_id}").json()
        sets = client.get(f"/subjects/{other['id']}/threshold-sets").json()
    assert job["pair"] == "all"
    assert job["result"]["threshold_set"]["proposed"] is False
    assert [s for s in sets if s["tuning_job_id"] == job_id] == []
    assert [row["pair"] for row in job["trace"]] == [
        p for p in ("W-S/S-W", "W-SA/SA-W", "W-SD/SD-W") for _ in range(4)
    ]


def _import(client: Any, subject_id: int, code: str, trials: list[Trial]) -> list[int]:
    visit = client.post("/sessions", json={"subject_id": subject_id})
    visit.raise_for_status()
    ids = []
    for k, trial in enumerate(trials, start=1):
        text = format_trial(replace(trial, metadata=dict(trial.metadata) | {"subject": code}))
        files = {"file": (f"{code}-{k}.csv", text, "text/csv")}
        response = client.post(f"/sessions/{visit.json()['id']}/trials/import", files=files)
        assert response.status_code == 201, response.text
        ids.append(response.json()["trials"][0]["id"])
    client.post(f"/sessions/{visit.json()['id']}/end").raise_for_status()
    return ids


def test_a_set_not_offered_is_approved_only_despite_each_regression(
    page: Page, demo_server: DemoServer
) -> None:
    """SBA of W-SD trained on a misaligned outlier, evaluated on a typical subject's trials:
    worse there (tests/api/test_tuning_verdict.py pins the same case), so not offered."""
    code = "LAB-DESPITE-01"
    outliers = simulate_cohort(7, seed=1, exo_model="ewalk", profile="outlier", n_trials=3)
    typical = simulate_cohort(3, seed=6, exo_model="ewalk", profile="typical", n_trials=3)
    with demo_server.client("clinician") as client:
        subject = client.post("/subjects", json={"code": code, "exo_model": "ewalk"})
        subject.raise_for_status()
        subject_id = subject.json()["id"]
        # Two training trials, as tests/api/test_tuning_verdict.py.
        train = _import(client, subject_id, code, [t.trial for t in outliers[6][1][:2]])
        evaluation = _import(client, subject_id, code, [t.trial for t in typical[2][1]])
        started = client.post(
            f"/subjects/{subject_id}/tuning-jobs",
            json={"method": "sba", "pair": "W-SD", "train_trial_ids": train,
                  "eval_trial_ids": evaluation},
        )  # fmt: skip
        started.raise_for_status()
        job_id = started.json()["id"]
        deadline = time.monotonic() + 60
        while (job := client.get(f"/tuning-jobs/{job_id}").json())["status"] != "succeeded":
            assert job["status"] in ("queued", "running"), job
            assert time.monotonic() < deadline, "the SBA job did not finish"
            time.sleep(0.2)
        (proposed,) = client.get(f"/subjects/{subject_id}/threshold-sets").json()
    regressions = proposed["metrics"]["regressions"]
    assert proposed["metrics"]["offered"] is False
    assert len(regressions) >= 2, regressions

    allow_console_errors(page, "409")  # the approval refused until every regression is ticked
    login(page, demo_server, "clinician")
    page.goto(f"/#/jobs/{job_id}")
    expect(page.locator('[data-hook="job-page"]')).to_have_attribute("data-job-status", "succeeded")
    verdict = page.locator('[data-hook="job-verdict"]')
    expect(verdict).to_have_attribute("data-offered", "false")
    expect(verdict).to_contain_text(job["result"]["proof"]["reason"])
    feel = page.locator('[data-hook="job-feel-table"]')
    expect(feel.locator('tr[data-measure="false_switches"]')).to_contain_text("worse")
    expect(feel.locator('tr[data-measure="wrong_mode"]')).to_contain_text("worse")
    listed = page.locator('[data-hook="job-not-offered"] li')
    expect(listed).to_have_count(len(regressions))
    approve = page.locator('[data-hook="job-approve"]')
    expect(approve).to_have_text("Approve despite…")
    expect(approve).to_have_attribute("data-despite", "true")
    screenshot(page, "job-not-offered", docs=True)

    approve.click()
    dialog = page.locator('[data-hook="approve-dialog"]')
    expect(dialog).to_be_visible()
    expect(dialog.locator('[data-hook="approve-verdict"]')).to_have_attribute(
        "data-offered", "false"
    )
    rows = dialog.locator('[data-hook="approve-feel"] tbody tr')
    expect(rows).to_have_count(3)
    expect(dialog.locator('tr[data-measure="false_switches_per_min"]')).to_contain_text("per min")
    items = dialog.locator('[data-hook="approve-despite-item"]')
    expect(items).to_have_count(len(regressions))
    for k, phrase in enumerate(regressions):
        expect(items.nth(k)).to_contain_text(phrase)
    page.locator('[data-hook="approve-password"]').fill(demo_server.accounts["clinician"].password)
    checks = dialog.locator('[data-hook="approve-despite-check"]')
    for k in range(len(regressions) - 1):  # all but the last: the page does not send it
        checks.nth(k).check()
    screenshot(page, "approve-despite-dialog", docs=True, full_page=False)
    page.locator('[data-hook="approve-submit"]').click()
    expect(page.locator('[data-hook="approve-error"]')).to_contain_text("Tick each point")
    expect(dialog).to_be_visible()
    with demo_server.client("clinician") as client:
        assert client.get(f"/subjects/{subject_id}/threshold-sets").json()[0]["status"] == (
            "proposed"
        )

    checks.nth(len(regressions) - 1).check()
    page.locator('[data-hook="approve-submit"]').click()
    expect(dialog).to_have_count(0)
    expect(page.locator('[data-hook="job-set-status"]')).to_have_text("approved")
    signed = "approved for use; approved despite: " + "; ".join(regressions)
    expect(page.locator('[data-hook="job-decision"]')).to_contain_text(signed)

    with demo_server.client("admin") as admin:
        (entry,) = admin.get(
            "/audit",
            params={"action": "threshold_set.approved", "entity_type": "threshold_set",
                    "entity_id": str(proposed["id"])},
        ).json()  # fmt: skip
    assert entry["after"]["despite"] == regressions
    assert entry["after"]["decision_meaning"] == signed

    page.goto(f"/#/subjects/{subject_id}")
    row = page.locator(f'[data-hook="subject-set-row"][data-set-id="{proposed["id"]}"]')
    expect(row.locator('[data-hook="subject-set-not-offered"]')).to_have_text("was not offered")
    # one accuracy (issue 20 #5): the approved set over every labelled trial, false switches beside
    measured = demo_server.client("clinician").get(
        f"/subjects/{subject_id}", params={"accuracy": True}
    )
    accuracy = measured.json()["accuracy"]
    assert (accuracy["set"], accuracy["version"]) == ("approved", proposed["version"])
    expect(page.locator('[data-hook="subject-accuracy"]')).to_contain_text(
        f"{accuracy['accuracy']:.1f} % ({accuracy['detected']}/{accuracy['labelled']})"
    )
    expect(page.locator('[data-hook="subject-accuracy"]')).to_contain_text("false switch")

    # Issue 20 #4: a job that started before this approval proposes the very values approved
    # since (its own baseline was the older set). Its page says so and offers no approval; the
    # server refuses one too (tests/api/test_set_verdicts.py). Made here as the race leaves it.
    raced_job = copy_of_job_proposing(demo_server, job_id, proposed["id"])
    page.goto(f"/#/jobs/{raced_job}")
    expect(page.locator('[data-hook="job-page"]')).to_have_attribute("data-job-status", "succeeded")
    unchanged = page.locator('[data-hook="job-set-unchanged"]')
    expect(unchanged).to_contain_text(f"same thresholds as Approved v{proposed['version']}")
    expect(page.locator('[data-hook="job-approve"]')).to_have_count(0)
    expect(page.locator('[data-hook="job-reject"]')).to_be_visible()
    screenshot(page, "job-unchanged", element=page.locator('[data-hook="job-set"]'))


def copy_of_job_proposing(demo_server: DemoServer, job_id: int, set_id: int) -> int:
    """A succeeded copy of job ``job_id`` whose proposed set has the values of set ``set_id``,
    written into the demo's database (what a job running across that set's approval leaves)."""
    engine = create_engine(f"sqlite:///{demo_server.data_dir / 'exotune.db'}")
    try:
        with Session(engine) as s, s.begin():
            job = s.get_one(TuningJobRow, job_id)
            values = {c.key: getattr(job, c.key) for c in TuningJobRow.__table__.columns}
            copy = TuningJobRow(**{k: v for k, v in values.items() if k != "id"})
            s.add(copy)
            s.flush()
            model = s.get_one(ThresholdSetRow, set_id)
            newest = s.scalar(
                select(func.max(ThresholdSetRow.version)).where(
                    ThresholdSetRow.subject_id == model.subject_id
                )
            )
            s.add(
                ThresholdSetRow(
                    subject_id=model.subject_id,
                    version=int(newest or 0) + 1,
                    status="proposed",
                    document=dict(model.document),
                    source_method=model.source_method,
                    tuning_job_id=copy.id,
                    created_by=model.created_by,
                    metrics={
                        "offered": True,
                        "approve_despite": [],
                        "regressions": [],
                        "reason": "Offered (proven against the set approved before).",
                        "judged": {"at": "proposal"},
                    },
                )  # fmt: skip
            )
            return int(copy.id)
    finally:
        engine.dispose()
