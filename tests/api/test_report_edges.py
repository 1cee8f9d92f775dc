"""The report's edges: odd trials, pseudonymity, concurrent PDF requests, no Chromium."""

from __future__ import annotations

import asyncio
import re
import sys
from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy import Engine, select

from exotune.core.trial import Trial
from exotune.core.trialio import format_trial
from exotune.server.db.base import Base
from exotune.server.report import pdf
from exotune.server.report.trajectories import sit_movements
from recordings_synth import exomove_csv, sim_trials

from .factories import make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .test_report import pdf_text
from .trialdata import for_subject, simulated

pytestmark = pytest.mark.anyio
#: A made-up person's name in an uploaded file's name (what a clinic's export may look like).
PERSON_FILE = "Mueller_Hans_walk1.csv"


@pytest.fixture(autouse=True)
def _no_cached_pdfs() -> None:
    """Forget the process's PDFs: the SQLite and PostgreSQL runs build the same documents."""
    pdf._cache.clear()


def cut(start: int, stop: int) -> Trial:
    """Samples ``start:stop`` of the simulated trial (walk, sit 844–1381, walk, stairs …)."""
    trial = simulated()
    assert trial.mode is not None
    return Trial(
        time_s=trial.time_s[start:stop] - trial.time_s[start],
        thigh_angle_deg=trial.thigh_angle_deg[start:stop],
        grf=trial.grf[start:stop],
        mode=trial.mode[start:stop],
        metadata=trial.metadata,
    )


async def subject_with_trials(
    api: Api, code: str, trials: list[tuple[str, Trial]]
) -> tuple[int, dict[str, str]]:
    """A subject with one session and ``trials`` imported (file name, trial); its id, headers."""
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=code).id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    for filename, trial in trials:
        response = await api.client.post(
            f"{API}/sessions/{visit.json()['id']}/trials/import",
            files={"file": (filename, format_trial(for_subject(trial, code)).encode())},
            headers=headers,
        )
        assert response.status_code == 201, response.text
    return subject_id, headers


def test_a_trial_that_starts_seated_has_no_stand_to_sit_movement() -> None:
    assert sit_movements(cut(950, 3000)) == []  # seated from its first sample: nothing to cut
    (movement,) = sit_movements(cut(0, 1200))  # ends seated: the movement into it is there
    assert movement[-1] - movement[0] > 20


@pytest.mark.parametrize(
    ("start", "stop"), [(950, 3000), (0, 1200)], ids=["starts-in-sit", "ends-in-sit"]
)
async def test_report_of_a_trial_that_starts_or_ends_in_sit(
    api: Api, start: int, stop: int
) -> None:
    code = f"RPT-SIT-{start}"
    subject_id, headers = await subject_with_trials(api, code, [("t.csv", cut(start, stop))])
    base = f"{API}/subjects/{subject_id}"
    page = await api.client.get(f"{base}/report.html", headers=headers)
    assert page.status_code == 200, page.text
    assert "<svg" in page.text  # its walk cycles are plotted
    assert "Left out:" not in page.text  # nothing about the trial failed
    response = await api.client.get(f"{base}/report.pdf", headers=headers)
    assert response.status_code == 200, response.text
    _, text = pdf_text(response.content)
    assert code in text


async def test_an_uploaded_file_name_is_kept_nowhere(api: Api) -> None:
    """File names may hold a person's name: not in the database, the API or the report."""
    subject_id, headers = await subject_with_trials(
        api, "RPT-PSEUDO", [(PERSON_FILE, cut(0, 3000))]
    )
    base = f"{API}/subjects/{subject_id}"
    trials = (await api.client.get(f"{base}/trials", headers=headers)).json()
    assert trials[0]["name"] is None
    # Read with the ExoMove preset, whose name pattern takes the file name apart.
    right, left = sim_trials()
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    preset = await api.client.post(
        f"{API}/sessions/{visit.json()['id']}/trials/import",
        data={"preset": "exomove", "leg": "right"},
        files={"file": (f"eWalk/{PERSON_FILE}", exomove_csv(right, left, n=1500).encode())},
        headers=headers,
    )
    assert preset.status_code == 201, preset.text
    with api.db() as s:
        stored = [
            repr(row) for table in Base.metadata.sorted_tables for row in s.execute(select(table))
        ]
    assert stored
    for part in ("Mueller", "Hans", "walk1"):
        assert not [row for row in stored if part in row], part
    page = await api.client.get(f"{base}/report.html", headers=headers)
    assert page.status_code == 200, page.text
    response = await api.client.get(f"{base}/report.pdf", headers=headers)
    assert response.status_code == 200, response.text
    _, text = pdf_text(response.content)
    for shown in (page.text, text, text.replace(" ", "")):
        for part in ("Mueller", "Hans", "walk1"):
            assert part not in shown, part
    assert f"trial 1 (id {trials[0]['id']})" in page.text
    assert f"trial 1 (id {trials[0]['id']})" in text


# -- PDF rendering: no waiting for the render lock, no DB connection while printing -----------


async def test_pdf_while_another_prints_is_503_at_once_with_retry_after(api: Api) -> None:
    subject_id, headers = await subject_with_trials(api, "RPT-BUSY", [])
    url = f"{API}/subjects/{subject_id}/report.pdf"
    assert pdf._render_lock.acquire(blocking=False)  # another request is printing
    try:
        busy = await api.client.get(url, headers=headers)
    finally:
        pdf._render_lock.release()
    assert busy.status_code == 503
    assert int(busy.headers["Retry-After"]) > 0
    assert "being printed" in busy.json()["detail"]
    again = await api.client.get(url, headers=headers)
    assert again.status_code == 200, again.text
    assert again.content.startswith(b"%PDF")


_connections_at_print: list[int] | None = None
_engine: Engine | None = None


def _note_chromium_start(event: str, args: tuple[Any, ...]) -> None:
    """Audit hook: how many connections of ``_engine`` are checked out when Chromium starts."""
    if _connections_at_print is None or _engine is None or event != "subprocess.Popen":
        return
    if "--headless" in (args[1] or []):
        _connections_at_print.append(_engine.pool.checkedout())  # type: ignore[attr-defined]


@pytest.fixture
def chromium_starts(api: Api) -> Iterator[list[int]]:
    """Each Chromium start while the test runs: the app's DB connections checked out then."""
    global _connections_at_print, _engine
    if not getattr(sys, "_exotune_report_hook", False):
        sys.addaudithook(_note_chromium_start)  # a hook stays for the process: added once
        sys._exotune_report_hook = True  # type: ignore[attr-defined]
    _connections_at_print, _engine = [], api.app.state.engine
    try:
        yield _connections_at_print
    finally:
        _connections_at_print, _engine = None, None


async def test_pdf_is_printed_with_no_database_connection_held(
    api: Api, chromium_starts: list[int]
) -> None:
    subject_id, headers = await subject_with_trials(api, "RPT-POOL", [("t.csv", cut(0, 1200))])
    response = await api.client.get(f"{API}/subjects/{subject_id}/report.pdf", headers=headers)
    assert response.status_code == 200, response.text
    assert chromium_starts == [0]


async def test_two_concurrent_pdf_requests_get_a_pdf_or_busy_and_print_once(
    api: Api, chromium_starts: list[int]
) -> None:
    subject_id, headers = await subject_with_trials(api, "RPT-TWICE", [])
    url = f"{API}/subjects/{subject_id}/report.pdf"
    responses = await asyncio.gather(*(api.client.get(url, headers=headers) for _ in range(2)))
    printed = [r for r in responses if r.status_code == 200]
    assert printed
    for response in responses:
        if response.status_code == 200:
            assert response.content.startswith(b"%PDF")
        else:  # the other one was printing: refused at once, never after waiting
            assert response.status_code == 503, response.text
            assert int(response.headers["Retry-After"]) > 0
            assert "being printed" in response.json()["detail"]
    # The second request, busy or served from the PDF cache, starts no Chromium of its own
    # (unless the two reports were stamped in different minutes: then they differ).
    stamps = {re.search(r"generated (\S+ \S+) UTC", pdf_text(r.content)[1]) for r in printed}
    assert len(chromium_starts) == len({m.group(1) for m in stamps if m})
