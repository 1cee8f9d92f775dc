"""The per-subject report through HTTP: HTML (self-contained) and PDF (real headless Chromium)."""

from __future__ import annotations

import asyncio
import io
import re
import unicodedata
from dataclasses import dataclass
from functools import cache
from html.parser import HTMLParser

import numpy as np
import pytest
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st
from pypdf import PdfReader

from exotune.core.events import EventKind
from exotune.core.pipeline import process_trial
from exotune.core.sim import simulate_cohort
from exotune.core.trial import Trial
from exotune.core.trialio import format_trial
from exotune.core.types import MODE_CODES, TRANSITIONS, Mode, ThresholdSet
from exotune.server.db.models import TuningJobRow
from exotune.server.jobs.runner import run_job
from exotune.server.report.trajectories import N_POINTS, SIT_END_DEG, gait_cycles, sit_movements
from exotune.server.services.evaluation import evaluate_trial
from exotune.server.settings import Settings

from .factories import PASSWORD, make_subject, make_token, make_user
from .helpers import API, Api, acknowledging, bearer, serving
from .trialdata import for_subject, simulated

pytestmark = pytest.mark.anyio
CODE = "RPT-007"
MEANING = "approved for a supervised trial"  # one of the list (issue 17)
NAMES = [t.value for t in TRANSITIONS]


@cache
def outlier_trials() -> list[Trial]:
    """Two trials of a small-step-descent outlier subject (eWALK): tuning W-SD helps."""
    cohort = simulate_cohort(1, seed=1, exo_model="ewalk", profile="outlier", n_trials=2)
    return [t.trial for t in cohort[0][1]]


@dataclass
class Built:
    """The subject of the report and what the test checks it against."""

    subject_id: int
    headers: dict[str, str]
    trial_ids: list[int]
    approved_set_id: int
    job_ids: dict[str, int]


async def _run_job(api: Api, subject_id: int, method: str) -> int:
    """A W-SD job of ``method`` run by the one job function (not in a worker)."""
    with api.db() as s:
        job = TuningJobRow(
            subject_id=subject_id,
            method=method,
            pair="W-SD/SD-W",
            params={"iterations": 6, "seed": 1},
            status="queued",
            progress={},
        )
        s.add(job)
        s.flush()
        job_id = job.id
    await asyncio.to_thread(run_job, api.app.state.settings, job_id)
    return job_id


async def build_subject(api: Api) -> Built:
    """Two imported labelled trials, a BO and a grid job finished, BO's proposal approved."""
    with api.db() as s:
        user = make_user(s, role="clinician", email="approver@clinic.example")
        headers = bearer(make_token(s, user))
        subject_id = make_subject(s, code=CODE).id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    for k, trial in enumerate(outlier_trials()):
        response = await api.client.post(
            f"{API}/sessions/{visit.json()['id']}/trials/import",
            files={"file": (f"t{k}.csv", format_trial(for_subject(trial, CODE)).encode())},
            headers=headers,
        )
        assert response.status_code == 201, response.text
    listed = await api.client.get(f"{API}/subjects/{subject_id}/trials", headers=headers)
    trial_ids = [t["id"] for t in listed.json()]
    assert len(trial_ids) == len(outlier_trials())
    jobs = {method: await _run_job(api, subject_id, method) for method in ("bo", "gsa")}
    listed = await api.client.get(f"{API}/subjects/{subject_id}/threshold-sets", headers=headers)
    proposal = next(row for row in listed.json() if row["tuning_job_id"] == jobs["bo"])
    approved = await api.client.post(
        f"{API}/threshold-sets/{proposal['id']}/approve",
        json={"password": PASSWORD, "meaning": MEANING} | acknowledging(proposal),
        headers=headers | {"If-Match": listed.headers["ETag"]},
    )
    assert approved.status_code == 200, approved.text
    return Built(subject_id, headers, trial_ids, proposal["id"], jobs)


def pooled(api: Api, trial_ids: list[int], set_id: int | None) -> dict[str, tuple[int, int]]:
    """(correct, total) per transition and overall, from the evaluation service."""
    out = dict.fromkeys([*NAMES, "overall"], (0, 0))
    with api.db() as s:
        for trial_id in trial_ids:
            report = evaluate_trial(s, trial_id=trial_id, threshold_set_id=set_id)
            for name in out:
                counts = report["overall"] if name == "overall" else report["transitions"][name]
                correct, total = out[name]
                out[name] = (correct + counts["correct"], total + counts["total"])
    return out


def felt_cells(api: Api, trial_ids: list[int], set_id: int | None) -> tuple[str, str]:
    """How the table prints false switches and wrong-mode time, from the evaluation service."""
    labelled = count = wrong = 0.0
    with api.db() as s:
        for trial_id in trial_ids:
            report = evaluate_trial(s, trial_id=trial_id, threshold_set_id=set_id)
            labelled += report["labelled_s"]
            count += report["false_switches"]["count"]
            wrong += report["wrong_mode"]["s"]
    assert labelled > 0
    switches = f"{int(count)} ({count / (labelled / 60):.2f} per min)"
    return switches, f"{wrong:.1f} s ({100 * wrong / labelled:.1f} %)"


def cell(correct: int, total: int) -> str:
    """How the accuracy table prints one cell."""
    accuracy = f"{100.0 * correct / total:.1f}" if total else "–"
    return f"{accuracy} % ({correct}/{total})"


class _TableRows(HTMLParser):
    """The body rows (``td`` texts) of the table whose ``data-hook`` is ``hook``."""

    def __init__(self, hook: str) -> None:
        super().__init__()
        self.hook, self.inside = hook, False
        self.rows: list[list[str]] = []
        self.cell: list[str] | None = None

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        if tag == "table" and ("data-hook", self.hook) in attrs:
            self.inside = True
        elif self.inside and tag == "tr":
            self.rows.append([])
        elif self.inside and tag == "td":
            self.cell = []

    def handle_endtag(self, tag: str) -> None:
        if tag == "table":
            self.inside = False
        elif tag == "td" and self.cell is not None:
            self.rows[-1].append(" ".join("".join(self.cell).split()))
            self.cell = None

    def handle_data(self, data: str) -> None:
        if self.cell is not None:
            self.cell.append(data)


def table_rows(html: str, hook: str) -> list[list[str]]:
    """The cells of each body row of the ``data-hook=hook`` table, in order."""
    parser = _TableRows(hook)
    parser.feed(html)
    return [row for row in parser.rows if row]  # the header row has th cells only


def pdf_text(data: bytes) -> tuple[int, str]:
    """Page count and the text of every page (whitespace folded, ligatures such as ﬁ undone)."""
    reader = PdfReader(io.BytesIO(data))
    text = " ".join(page.extract_text() or "" for page in reader.pages)
    return len(reader.pages), re.sub(r"\s+", " ", unicodedata.normalize("NFKC", text))


def assert_self_contained(html: str) -> None:
    """No outside URL in any src/href/url(), no script; the figures are inline SVG."""
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", html, re.I)
    assert not re.search(r"url\(\s*['\"]?\s*(https?:)?//", html, re.I)
    assert not re.search(r"@import", html, re.I)
    assert "<script" not in html.lower()
    assert "<svg" in html
    assert "http" not in re.sub(r'xmlns(:\w+)?="http[^"]*"', "", html)  # no address at all


async def test_report_pdf_and_html_of_a_tuned_subject(api: Api) -> None:
    built = await build_subject(api)
    base = f"{API}/subjects/{built.subject_id}"

    page = await api.client.get(f"{base}/report.html", headers=built.headers)
    assert page.status_code == 200, page.text
    assert page.headers["content-type"].startswith("text/html")
    assert page.headers["content-security-policy"].startswith("default-src 'none'")
    html = page.text
    assert_self_contained(html)
    assert html.count("<svg") >= 3  # history, trajectories, the W-SD evidence
    assert "No approved threshold set yet" not in html

    response = await api.client.get(f"{base}/report.pdf", headers=built.headers)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/pdf"
    disposition = response.headers["content-disposition"]
    assert re.fullmatch(
        rf'attachment; filename="exotune-report-{CODE}-\d{{4}}-\d{{2}}-\d{{2}}\.pdf"', disposition
    )
    assert response.content.startswith(b"%PDF")
    pages, text = pdf_text(response.content)
    assert 5 <= pages <= 12  # one page per section at least, a few more for tables and plots
    assert CODE in text
    assert "ewalk" in text
    defaults = pooled(api, built.trial_ids, None)
    approved = pooled(api, built.trial_ids, built.approved_set_id)
    assert defaults["overall"][1] > 0
    assert defaults != approved  # else a swap of the two columns would go unseen
    expected = [
        [name, cell(*defaults[name]), cell(*approved[name])] for name in [*NAMES, "overall"]
    ]
    felt = [felt_cells(api, built.trial_ids, s) for s in (None, built.approved_set_id)]
    expected += [
        ["false switches", felt[0][0], felt[1][0]],
        ["time in a wrong mode", felt[0][1], felt[1][1]],
    ]
    assert table_rows(html, "report-accuracy") == expected  # in order: defaults, then approved
    for row in expected:
        assert " ".join(row) in text, row[0]  # the PDF's row reads the same, left to right
    squeezed = text.replace(" ", "")  # a table cell may break "W-SD" after its hyphen
    assert MEANING.replace(" ", "") in squeezed
    assert "approver@clinic.example" in squeezed
    for job_id in built.job_ids.values():
        assert f"job {job_id}" in text
    # Each job's accuracy has its false switches, wrong-mode time and basis beside it (issue 20).
    with api.db() as s:
        results = {k: s.get_one(TuningJobRow, j).result for k, j in built.job_ids.items()}
    rows = table_rows(html, "report-jobs")
    job_rows = [row for row in rows if len(row) > 2]
    verdicts = [row[1] for row in rows if len(row) == 2]  # the verdict under each job's row
    assert len(job_rows) == len(verdicts) == len(results)
    for row, verdict, result in zip(job_rows, verdicts, results.values(), strict=True):
        wrong = result["proof"]["deltas"]["wrong_mode_s"]
        assert row[8] == f"{wrong['before']:.1f} s → {wrong['after']:.1f} s", row
        basis = {"evaluation trials": "on the evaluation trials",
                 "leave-one-trial-out": "on held-out trials (leave-one-trial-out)"}  # fmt: skip
        assert basis[result["proof"]["basis"]] in verdict, verdict
    for mode in ("walk", "sit", "stair ascent", "stair descent"):
        assert re.search(rf"{mode} \(n = [1-9]\d*\)", text), mode  # each mode has cycles


async def test_report_of_an_empty_subject_says_what_is_missing(api: Api) -> None:
    with api.db() as s:
        observer = bearer(make_token(s, make_user(s, role="observer")))
        subject_id = make_subject(s, code="RPT-EMPTY").id
    page = await api.client.get(f"{API}/subjects/{subject_id}/report.html", headers=observer)
    assert page.status_code == 200, page.text
    assert_self_contained_without_figures(page.text)
    response = await api.client.get(f"{API}/subjects/{subject_id}/report.pdf", headers=observer)
    assert response.status_code == 200, response.text
    pages, text = pdf_text(response.content)
    assert 1 <= pages <= 6
    assert "RPT-EMPTY" in text
    for sentence in (
        "No sessions yet",
        "No labelled trials",
        "no approved threshold set yet",
        "No threshold sets yet",
        "No finished tuning jobs",
    ):
        assert sentence in text, sentence

    # the report follows the data: a new session shows at once (no stale cached report)
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=clinician
    )
    assert visit.status_code == 201, visit.text
    again = await api.client.get(f"{API}/subjects/{subject_id}/report.html", headers=observer)
    assert "No sessions yet" not in again.text
    assert f"session {visit.json()['id']}" in again.text


def assert_self_contained_without_figures(html: str) -> None:
    """An empty report: no outside URL, no script, and nothing to plot."""
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", html, re.I)
    assert "<script" not in html.lower()
    assert "<svg" not in html


async def test_report_of_an_unknown_subject_is_404(api: Api) -> None:
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="observer")))
    for kind in ("html", "pdf"):
        response = await api.client.get(f"{API}/subjects/999999/report.{kind}", headers=headers)
        assert response.status_code == 404
        assert "subject" in response.json()["detail"]


async def test_report_needs_a_login(api: Api) -> None:
    with api.db() as s:
        subject_id = make_subject(s).id
    for kind in ("html", "pdf"):
        response = await api.client.get(f"{API}/subjects/{subject_id}/report.{kind}")
        assert response.status_code == 401


async def test_pdf_without_chromium_is_503_before_building_a_report(settings: Settings) -> None:
    missing = settings.model_copy(update={"chromium_path": "/nonexistent/chromium"})
    async with serving(missing) as api:
        with api.db() as s:
            headers = bearer(make_token(s, make_user(s, role="clinician")))
            subject_id = make_subject(s).id
        response = await api.client.get(f"{API}/subjects/{subject_id}/report.pdf", headers=headers)
        assert response.status_code == 503
        detail = response.json()["detail"]
        assert "EXOTUNE_CHROMIUM_PATH" in detail
        assert "apt-get install chromium" in detail
        # found missing before any report was built; the login is still checked first
        assert not getattr(api.app.state, "reports", None) or not api.app.state.reports.values
        unauthenticated = await api.client.get(f"{API}/subjects/{subject_id}/report.pdf")
        assert unauthenticated.status_code == 401
        html = await api.client.get(f"{API}/subjects/{subject_id}/report.html", headers=headers)
        assert html.status_code == 200  # the HTML needs no Chromium
    failing = settings.model_copy(update={"chromium_path": "/bin/false"})
    async with serving(failing) as api:
        with api.db() as s:
            headers = bearer(make_token(s, make_user(s, role="clinician")))
            subject_id = make_subject(s, code="RPT-FAILS").id
        response = await api.client.get(f"{API}/subjects/{subject_id}/report.pdf", headers=headers)
        assert response.status_code == 503
        assert "exited with status 1 without writing the PDF" in response.json()["detail"]


# -- the trajectories' cutting rules (pure functions, no database) ------------------------


@hypothesis_settings(max_examples=40, deadline=None)
@given(
    standing_deg=st.floats(-5, 15),
    seated_deg=st.floats(70, 110),
    duration_s=st.floats(0.6, 2.0),
    label_delay_s=st.floats(0.0, 0.5),
)
def test_a_stand_to_sit_movement_is_cut_from_rest_to_seat(
    standing_deg: float, seated_deg: float, duration_s: float, label_delay_s: float
) -> None:
    rate_hz, start_s = 100.0, 4.0
    time_s = np.arange(0, 12.0, 1 / rate_hz)
    phase = np.clip((time_s - start_s) / duration_s, 0, 1)
    angle = standing_deg + (seated_deg - standing_deg) * (1 - np.cos(np.pi * phase)) / 2
    mode = np.where(
        (time_s >= start_s + label_delay_s) & (time_s < 10.0), MODE_CODES[Mode.SIT], 0
    ).astype(np.int8)
    trial = Trial(time_s, angle, np.zeros_like(time_s), mode=mode)
    (movement,) = sit_movements(trial)
    assert len(movement) == N_POINTS
    assert abs(movement[0] - standing_deg) < 2.0
    assert seated_deg - SIT_END_DEG - 0.5 <= movement[-1] <= seated_deg
    assert np.all(np.diff(movement) >= -1e-9)  # the rise only, no standing or seated part


def test_gait_cycles_lie_inside_their_mode_and_leave_out_its_edges() -> None:
    trial = simulated()
    events = process_trial(trial, ThresholdSet.default("ewalk")).events
    assert trial.mode is not None
    hs = events.index[events.of_kind(EventKind.HS)]
    for mode in (Mode.WALK, Mode.STAIR_ASCENT, Mode.STAIR_DESCENT):
        cycles = gait_cycles(trial, events, mode)
        code = MODE_CODES[mode]
        inside = np.flatnonzero(trial.mode[hs] == code)
        assert 0 < len(cycles) <= max(len(inside) - 3, 0), mode
        assert all(len(c) == N_POINTS for c in cycles)
    assert gait_cycles(trial, events, Mode.SIT) == []  # no strides while seated
