"""One accuracy everywhere (issue 20): wherever a page shows an accuracy, the false switches and
the time in a wrong mode of the same replay are beside it, and the basis (which set, which
trials) is named in words: subjects list, subject page (summary and set history), job page,
trial review."""

from __future__ import annotations

from playwright.sync_api import Page, expect

from .conftest import DemoServer, login, screenshot
from .test_fleet import sel, wait_for_demo_proposal

#: How the pages name where a set's before → after were proven (tuning/terms.js PROOF_BASIS).
PROOF_BASIS = {
    "evaluation trials": "on the evaluation trials",
    "leave-one-trial-out": "on held-out trials (leave-one-trial-out)",
    "labelled trials": "on the subject's labelled trials",
    "live trials": "on the live trials it did not train on",
    "none": "on no unseen trial",
}


def test_accuracy_has_false_switches_wrong_mode_and_basis_on_every_page(
    page: Page, demo_server: DemoServer
) -> None:
    wait_for_demo_proposal(demo_server)
    client = demo_server.client("clinician")
    (subject,) = client.get("/subjects", params={"q": "SIM-004", "accuracy": True}).json()
    accuracy = subject["accuracy"]
    login(page, demo_server, "clinician")

    # Subjects list: the figure with both felt figures, the basis in words under it.
    row = page.locator(sel("subjects-row", code="SIM-004"))
    figure = row.locator(sel("subjects-accuracy"))
    expect(figure).to_contain_text(f"{accuracy['accuracy']:.1f} %")
    expect(figure).to_contain_text("false switch")
    expect(figure).to_contain_text(f"{accuracy['wrong_mode_s']:.1f} s")
    expect(figure).to_contain_text("in a wrong mode")
    expect(row.locator(sel("subjects-accuracy-basis"))).to_have_text(
        f"Table I defaults over {accuracy['trials']} labelled trials"
    )
    screenshot(page, "accuracy-subjects-list")

    # Subject page: the summary says the same, and each judged set in the history has its
    # false switches, wrong-mode time and where it was proven beside its accuracy.
    page.goto(f"/#/subjects/{subject['id']}")
    summary = page.locator(sel("subject-accuracy"))
    expect(summary).to_contain_text(f"{accuracy['accuracy']:.1f} %")
    expect(summary).to_contain_text("false switch")
    expect(summary).to_contain_text(f"{accuracy['wrong_mode_s']:.1f} s")
    expect(summary).to_contain_text(f"Table I defaults over {accuracy['trials']} labelled trials")
    sets = client.get(f"/subjects/{subject['id']}/threshold-sets").json()
    judged = [s for s in sets if "after_wrong_mode_s" in (s["metrics"] or {})]
    assert judged, sets
    for s in judged:
        m = s["metrics"]
        set_row = page.locator(sel("subject-set-row", set_id=str(s["id"])))
        expect(set_row.locator(sel("subject-set-accuracy"))).to_contain_text(" → ")
        expect(set_row.locator(sel("subject-set-false-switches"))).to_contain_text("per min")
        expect(set_row.locator(sel("subject-set-wrong-mode"))).to_have_text(
            f"{m['before_wrong_mode_s']:.1f} s → {m['after_wrong_mode_s']:.1f} s"
        )
        expect(set_row.locator(sel("subject-set-basis"))).to_have_text(
            PROOF_BASIS[m["proof_basis"]]
        )
    screenshot(page, "accuracy-subject-page")

    # Job page: the overall accuracy names its trials; false switches and wrong mode beside it.
    jobs = client.get(f"/subjects/{subject['id']}/tuning-jobs").json()
    job = min(jobs, key=lambda j: j["id"])
    basis = client.get(f"/tuning-jobs/{job['id']}").json()["result"]["proof"]["basis"]
    page.goto(f"/#/jobs/{job['id']}")
    result = page.locator(sel("job-summary"))
    expect(result).to_contain_text(f"Overall accuracy {PROOF_BASIS[basis]}")
    expect(result).to_contain_text("False switches")
    expect(result).to_contain_text("Time in a wrong mode")
    expect(page.locator(sel("job-feel-table"))).to_be_visible()
    screenshot(page, "accuracy-job-page")

    # Trial review: the accuracy table names its set and that it is this one trial.
    trials = client.get(f"/subjects/{subject['id']}/trials").json()
    page.goto(f"/#/trials/{trials[0]['id']}")
    table = page.locator(sel("trial-accuracy"))
    expect(table.locator("caption")).to_contain_text("Table I defaults on this trial")
    feel = page.locator(sel("trial-feel"))
    expect(feel.locator('[data-measure="false_switches"]')).to_be_visible()
    expect(feel.locator('[data-measure="wrong_mode"]')).to_be_visible()
    screenshot(page, "accuracy-trial-review")

    # The report (HTML): the tuning jobs' table shows their wrong-mode time and proof trials.
    page.goto(f"/api/v1/subjects/{subject['id']}/report.html")
    expect(page.locator('[data-hook="report-accuracy"]')).to_contain_text("time in a wrong mode")
    expect(page.locator('[data-hook="report-verdict"]').first).to_contain_text("trials")
    expect(page.locator('[data-hook="report-jobs"]')).to_contain_text("Wrong mode")
    expect(page.locator('[data-hook="report-job-wrong-mode"]').first).to_contain_text(" s → ")
    screenshot(page, "accuracy-report")
