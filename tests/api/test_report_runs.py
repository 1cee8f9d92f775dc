"""The report's personalization runs and live proof, against the scoreboard's own answer.

A simulated device streams a trial of a run's session, the observer labels it, the trial
stops (shadow_world.py, as test_scoreboard.py does); the report's section 6 must show the
unseen trials and both sets' sums that ``GET /personalization-runs/{id}/scoreboard`` answers,
and its verdict — without writing a score row (the report is a read). An approved candidate
carries its live proof in the threshold history: better on the unseen live trials, or the
``live: …`` regressions its approver confirmed.
"""

from __future__ import annotations

import html as markup
import re
from collections.abc import AsyncIterator
from typing import Any

import pytest
from sqlalchemy import func, select

from exotune.core.tuning.proof import judge_untrained
from exotune.server.db.models import ShadowScoreRow
from exotune.server.services.approvals import LIVE_PREFIX
from exotune.server.settings import Settings

from .factories import make_subject, make_token, make_user
from .helpers import API, Api, bearer, serving
from .shadow_world import (
    BAD,
    GOOD,
    TABLE_I,
    World,
    add_step,
    approve,
    make_world,
    own_despite,
    record,
    stored,
    unthrottled,
)
from .test_report import pdf_text, table_rows

pytestmark = pytest.mark.anyio
PROOF_KEYS = ("labelled", "detected", "missed", "false_switches", "wrong_mode_s")


@pytest.fixture
async def api(settings: Settings) -> AsyncIterator[Api]:
    """The app on this test's database, the device rate limit lifted."""
    async with serving(unthrottled(settings)) as running:
        yield running


async def _recorded(api: Api, candidate: Any) -> World:
    """A run whose step proposed ``candidate`` (trained on nothing), its trial streamed,
    labelled and stopped."""
    with api.db() as s:
        world = make_world(s, candidate=candidate)
    await record(api, world)
    return world


async def _report(api: Api, world: World) -> str:
    page = await api.client.get(
        f"{API}/subjects/{world.subject_id}/report.html", headers=world.clinician
    )
    assert page.status_code == 200, page.text
    return page.text


async def _scoreboard(api: Api, world: World) -> dict[str, Any]:
    answer = await api.client.get(
        f"{API}/personalization-runs/{world.run_id}/scoreboard", headers=world.clinician
    )
    assert answer.status_code == 200, answer.text
    return dict(answer.json())


def _score_rows(api: Api, world: World) -> int:
    with api.db() as s:
        query = select(func.count()).select_from(ShadowScoreRow)
        return int(s.scalar(query.where(ShadowScoreRow.run_id == world.run_id)) or 0)


def _cell(key: str, value: Any) -> str:
    """How the proof table prints a sum."""
    return f"{float(value):.1f}" if key.endswith("_s") else str(value)


def _proof_table(board: dict[str, Any], titles: list[str]) -> list[list[str]]:
    """The rows the proof table must hold: each sum of the scoreboard, approved then candidate."""
    unseen = board["unseen"]
    return [
        [title, _cell(key, unseen["approved"][key]), _cell(key, unseen["candidate"][key])]
        for key, title in zip(PROOF_KEYS, titles, strict=True)
    ]


def _text(html: str) -> str:
    """The document's text, tags removed and whitespace folded."""
    return " ".join(markup.unescape(re.sub(r"<[^>]+>", " ", html)).split())


def _live_proof_lines(html: str) -> list[str]:
    """The threshold history's live-proof lines, as text."""
    found = re.findall(r'data-hook="report-live-proof">([^<]*)<', html)
    return [" ".join(markup.unescape(line).split()) for line in found]


def _section(html: str, hook: str) -> str:
    start = html.index(f'<section id="{hook}"')
    return html[start : html.index("</section>", start)]


async def test_a_finished_runs_live_proof_is_the_scoreboards(api: Api) -> None:
    world = await _recorded(api, GOOD)
    stopped = await api.client.post(
        f"{API}/personalization-runs/{world.run_id}/stop", headers=world.clinician
    )
    assert stopped.status_code == 200, stopped.text
    html = await _report(api, world)
    assert _score_rows(api, world) == 0  # the report scored the trial without storing it
    board = await _scoreboard(api, world)
    assert _score_rows(api, world) == 2  # the API stores its rows (approved, candidate)
    unseen = board["unseen"]
    assert unseen["trial_ids"] == [world.trial_id]
    assert unseen["approved"] != unseen["candidate"]  # a swap of the columns would show

    [run_row] = table_rows(html, "report-runs")
    assert run_row[0:2] == [f"run {world.run_id}", f"session {world.session_id}"]
    assert run_row[4] == "ended: a clinician stopped it"
    assert run_row[5] == "BO: W-S/S-W, W-SA/SA-W, W-SD/SD-W"
    assert run_row[6:] == ["1", "v1 (step 1), proposed"]
    titles = [
        "labelled transitions",
        "detected",
        "missed",
        "false switches",
        "time in a wrong mode (s)",
    ]
    hook = f"report-proof-{world.run_id}-{world.candidate_id}"
    assert table_rows(html, hook) == _proof_table(board, titles)
    section = _text(_section(html, "runs"))
    assert f"Unseen live trials: trial 1 (id {world.trial_id})." in section
    assert "Table I defaults candidate v1" in section  # the headers: the base, the candidate
    assert board["ready_to_sign"] is True
    assert f"Ready to sign. {board['verdict']['reason']}" in section

    response = await api.client.get(
        f"{API}/subjects/{world.subject_id}/report.pdf", headers=world.clinician
    )
    assert response.status_code == 200, response.text
    _, text = pdf_text(response.content)
    assert "6. Personalization runs" in text
    for row in _proof_table(board, titles):
        assert " ".join(row) in text, row[0]


async def test_a_regressing_candidate_is_not_ready_and_its_approval_names_the_live_phrases(
    api: Api,
) -> None:
    world = await _recorded(api, BAD)
    board = await _scoreboard(api, world)
    live = list(board["verdict"]["regressions"])
    assert live == list(judge_untrained([stored()], TABLE_I, BAD).regressions)
    assert live
    section = _text(_section(await _report(api, world), "runs"))
    assert f"Not ready to sign. {board['verdict']['reason']}" in section
    refused = await approve(api, world, None)
    assert refused.status_code == 409, refused.text
    phrases = [LIVE_PREFIX + p for p in live]
    approved = await approve(api, world, own_despite(api, world.candidate_id or 0) + phrases)
    assert approved.status_code == 200, approved.text
    html = await _report(api, world)
    [line] = _live_proof_lines(html)
    confirmed = "; ".join(phrases)
    confirmed_by = "Approved despite a live regression: the approver confirmed"
    assert line.startswith(f"{confirmed_by} “{confirmed}”")
    assert "(recorded at approval)" in line
    # judged now against the Table I defaults it replaced, as the approval judged it
    assert line.endswith(f"against the Table I defaults: {board['verdict']['reason']}")


async def test_an_approved_candidate_has_its_live_proof_in_the_history(api: Api) -> None:
    world = await _recorded(api, GOOD)
    before = await _scoreboard(api, world)
    assert before["ready_to_sign"] is True
    approved = await approve(api, world, None)
    assert approved.status_code == 200, approved.text
    html = await _report(api, world)
    verdict = judge_untrained([stored()], TABLE_I, GOOD, basis="live trials")
    assert verdict.offered
    [line] = _live_proof_lines(html)
    expected = (
        f"Approved with live proof: candidate better on 1 unseen live trial "
        f"(trial 1; id {world.trial_id}) than the Table I defaults — it "
        f"{'; '.join(verdict.gains)}, and is worse in nothing (judged now; no live regression "
        "at approval)."
    )
    assert line == expected
    assert before["verdict"]["gains"] == list(verdict.gains)  # what the approver was shown
    # the run's candidate was approved: the runs section says so, with that line, and keeps
    # its proof beside the Table I defaults the device ran during the run (not beside itself)
    [note] = re.findall(r'data-hook="report-run-approved">(.*?)</p>', html, re.S)
    assert " ".join(markup.unescape(note).split()) == (
        "The candidate v1 was approved (approved now); below, the live proof beside Table I "
        "defaults, the set approved during the run. " + expected
    )
    after = await _scoreboard(api, world)
    assert after["approved"] == {"set_id": None, "version": None}
    assert after["unseen"] == before["unseen"]
    assert f'data-hook="report-proof-{world.run_id}-{world.candidate_id}"' in html


async def test_a_later_approval_is_judged_against_the_set_it_replaced(api: Api) -> None:
    world = await _recorded(api, GOOD)
    assert (await approve(api, world, None)).status_code == 200
    with api.db() as s:  # a later step's set (the helper writes it even though the run ended)
        second_id = add_step(s, world, BAD, trained_on_trial=False)
    live = judge_untrained([stored()], GOOD, BAD, basis="live trials")
    assert live.regressions  # against v1 (approved now), not against Table I
    refused = await approve(api, world, None, second_id, version=2)
    assert refused.status_code == 409, refused.text
    phrases = [LIVE_PREFIX + p for p in live.regressions]
    despite = own_despite(api, second_id) + phrases
    assert (await approve(api, world, despite, second_id, version=2)).status_code == 200
    first, second = _live_proof_lines(await _report(api, world))  # oldest version first
    assert first.startswith("Approved with live proof: candidate better on 1 unseen live trial")
    assert "than the Table I defaults" in first  # v1 replaced no set: judged against Table I
    assert second.startswith(
        f"Approved despite a live regression: the approver confirmed “{'; '.join(phrases)}”"
    )
    assert second.endswith(f"against v1, the set it replaced: {live.reason}")


async def test_a_new_step_shows_at_once_though_it_is_not_audited(api: Api) -> None:
    world = await _recorded(api, GOOD)
    first = _text(_section(await _report(api, world), "runs"))
    assert "v1 (step 1), proposed" in first
    with api.db() as s:  # a step as the runner writes it; the report is cached until then
        second_id = add_step(s, world, BAD, trained_on_trial=False)
    html = await _report(api, world)
    assert "v2 (step 2), proposed" in _text(_section(html, "runs"))
    board = await _scoreboard(api, world)
    assert board["candidate"]["set_id"] == second_id
    hook = f"report-proof-{world.run_id}-{second_id}"
    assert table_rows(html, hook)[1][1:] == [
        str(board["unseen"]["approved"]["detected"]),
        str(board["unseen"]["candidate"]["detected"]),
    ]
    assert f"report-proof-{world.run_id}-{world.candidate_id}" in html  # earlier, still proposed


async def test_without_runs_the_report_says_so(api: Api) -> None:
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="observer")))
        subject_id = make_subject(s, code="RPT-NORUN").id
    page = await api.client.get(f"{API}/subjects/{subject_id}/report.html", headers=headers)
    assert page.status_code == 200, page.text
    section = _text(_section(page.text, "runs"))
    assert "No personalization runs" in section
    assert table_rows(page.text, "report-runs") == []


async def test_a_run_without_a_candidate_says_so(api: Api) -> None:
    with api.db() as s:
        world = make_world(s, candidate=None)
    section = _text(_section(await _report(api, world), "runs"))
    assert "No candidate yet" in section
    [run_row] = table_rows(await _report(api, world), "report-runs")
    assert run_row[4] == "active"
    assert run_row[-1] == "no candidate yet"
