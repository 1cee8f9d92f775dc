"""The run's scoreboard over HTTP: its numbers are core's ``match_transitions``, computed here.

A simulated device streams a trial, the observer labels it (one label per labelled change
of the simulated observer), the trial stops; the scoreboard's rows (Table I, the subject
having no approved set, and the run's candidate) are compared with the detectors, FSM and
matching of the core run in the test on the values as stored (float32). Then: a label
deleted (rescored), a trial the candidate trained on (not unseen), eight concurrent
fetches (one row per trial × set), and approval with the live verdict's regressions.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from sqlalchemy import func, select

from exotune.core.accuracy import match_transitions
from exotune.core.events import detect_events
from exotune.core.fsm import replay
from exotune.core.trial import Trial
from exotune.core.tuning.proof import judge_untrained
from exotune.core.types import ThresholdSet
from exotune.server.db.models import AuditEventRow, ShadowScoreRow, ThresholdSetRow
from exotune.server.services.approvals import LIVE_PREFIX
from exotune.server.settings import Settings

from .factories import make_token, make_user
from .helpers import API, Api, bearer, serving
from .shadow_world import (
    BAD,
    GOOD,
    TABLE_I,
    World,
    approve,
    label_bodies,
    make_world,
    modes_of_labels,
    record,
    stored,
    unthrottled,
)

pytestmark = pytest.mark.anyio


@pytest.fixture
async def api(settings: Settings) -> AsyncIterator[Api]:
    """The app on this test's database, the device rate limit lifted."""
    async with serving(unthrottled(settings)) as running:
        yield running


def expected_row(trial: Trial, thresholds: ThresholdSet) -> dict[str, Any]:
    """The scoreboard's numbers, from core's detectors, FSM and matching."""
    events = detect_events(trial, thresholds.thr_band_deg, thresholds.detector)
    accuracy = match_transitions(trial, events, replay(events, thresholds))
    detected = sum(d.detected for d in accuracy.detections)
    return {
        "detected": detected,
        "missed": len(accuracy.detections) - detected,
        "labelled": len(accuracy.detections),
        "false_switches": len(accuracy.false_switches),
        "wrong_mode_s": pytest.approx(accuracy.wrong_mode_s, abs=1e-9),
        "labelled_s": pytest.approx(accuracy.labelled_s, abs=1e-9),
    }


def numbers(row: dict[str, Any]) -> dict[str, Any]:
    keys = ("detected", "missed", "labelled", "false_switches", "wrong_mode_s", "labelled_s")
    return {k: row[k] for k in keys}


async def _world(api: Api, **kwargs: Any) -> World:
    with api.db() as s:
        return make_world(s, **kwargs)


async def _scoreboard(api: Api, world: World) -> dict[str, Any]:
    answer = await api.client.get(
        f"{API}/personalization-runs/{world.run_id}/scoreboard", headers=world.clinician
    )
    assert answer.status_code == 200, answer.text
    return answer.json()


def _rows_in_db(api: Api, world: World) -> int:
    with api.db() as s:
        query = select(func.count()).where(ShadowScoreRow.run_id == world.run_id)
        return int(s.scalar(query.select_from(ShadowScoreRow)) or 0)


async def test_the_rows_are_core_match_transitions_and_the_verdict_judge_untrained(
    api: Api,
) -> None:
    world = await _world(api, candidate=GOOD)
    await record(api, world)
    board = await _scoreboard(api, world)
    trial = stored()
    assert board["run_id"] == world.run_id
    assert board["approved"] == {"set_id": None, "version": None}  # Table I: no approved set
    assert board["candidate"] == {"set_id": world.candidate_id, "version": 1, "step": 1}
    (entry,) = board["trials"]
    assert (entry["trial_id"], entry["number"], entry["status"], entry["labelled"]) == (
        world.trial_id,
        1,
        "stopped",
        True,
    )
    approved, candidate = entry["rows"]
    assert (approved["role"], approved["set_id"], approved["trained_on"]) == (
        "approved",
        None,
        False,
    )
    assert (candidate["role"], candidate["set_id"], candidate["trained_on"]) == (
        "candidate",
        world.candidate_id,
        False,
    )
    assert numbers(approved) == expected_row(trial, TABLE_I)
    assert numbers(candidate) == expected_row(trial, GOOD)
    assert numbers(approved) != numbers(candidate)
    assert board["unseen"]["trial_ids"] == [world.trial_id]
    assert board["unseen"]["approved"] == numbers(approved)
    assert board["unseen"]["candidate"] == numbers(candidate)
    verdict = judge_untrained([trial], TABLE_I, GOOD, basis="live trials")
    assert verdict.offered
    assert verdict.reason.startswith("Offered: on the live trials it did not train on it ")
    assert board["verdict"] == {
        "offered": True,
        "reason": verdict.reason,
        "basis": "live trials",
        "regressions": [],
        "gains": list(verdict.gains),
    }
    assert board["ready_to_sign"] is True
    assert _rows_in_db(api, world) == 2


async def test_a_deleted_label_is_rescored_in_the_same_rows(api: Api) -> None:
    world = await _world(api, candidate=BAD)
    await record(api, world)
    before = await _scoreboard(api, world)
    labels = await api.client.get(f"{API}/trials/{world.trial_id}/labels", headers=world.clinician)
    last = max(labels.json(), key=lambda label: label["corrected_t_s"])
    deleted = await api.client.delete(f"{API}/labels/{last['id']}", headers=world.clinician)
    assert deleted.status_code == 204
    after = await _scoreboard(api, world)
    kept = [b for b in label_bodies() if b["client_id"] != last["client_id"]]
    trial = stored()
    relabelled = replace(trial, mode=modes_of_labels(trial.time_s, kept))
    approved, candidate = after["trials"][0]["rows"]
    assert numbers(approved) == expected_row(relabelled, TABLE_I)
    assert numbers(candidate) == expected_row(relabelled, BAD)
    assert numbers(candidate) != numbers(before["trials"][0]["rows"][1])
    assert _rows_in_db(api, world) == 2  # updated, not added


async def test_a_trial_the_candidate_trained_on_is_not_unseen(api: Api) -> None:
    world = await _world(api, candidate=GOOD, trained_on_trial=True)
    await record(api, world)
    board = await _scoreboard(api, world)
    approved, candidate = board["trials"][0]["rows"]
    assert (approved["trained_on"], candidate["trained_on"]) == (False, True)
    assert board["unseen"]["trial_ids"] == []
    zeros = {"detected": 0, "missed": 0, "labelled": 0, "false_switches": 0}
    assert board["unseen"]["candidate"] == zeros | {"wrong_mode_s": 0.0, "labelled_s": 0.0}
    assert board["verdict"]["basis"] == "none"
    assert board["verdict"]["offered"] is False
    assert board["ready_to_sign"] is False


async def test_without_a_candidate_the_approved_rows_only_and_no_verdict(api: Api) -> None:
    world = await _world(api, candidate=None)
    await record(api, world)
    board = await _scoreboard(api, world)
    assert board["candidate"] is None
    assert board["verdict"] is None
    assert board["ready_to_sign"] is False
    (approved,) = board["trials"][0]["rows"]
    assert numbers(approved) == expected_row(stored(), TABLE_I)


async def test_an_unlabelled_trial_has_no_rows_and_an_unknown_run_is_404(api: Api) -> None:
    world = await _world(api)
    await record(api, world, labels=[])
    board = await _scoreboard(api, world)
    assert board["trials"][0]["labelled"] is False
    assert board["trials"][0]["rows"] == []
    assert board["verdict"]["basis"] == "none"
    missing = await api.client.get(
        f"{API}/personalization-runs/999999/scoreboard", headers=world.clinician
    )
    assert missing.status_code == 404
    assert "999999" in missing.json()["detail"]


async def test_an_observer_may_read_it(api: Api) -> None:
    world = await _world(api)
    with api.db() as s:
        observer = bearer(make_token(s, make_user(s, role="observer")))
    answer = await api.client.get(
        f"{API}/personalization-runs/{world.run_id}/scoreboard", headers=observer
    )
    assert answer.status_code == 200, answer.text


@pytest.mark.parametrize("fetches", [2, 8])
async def test_concurrent_fetches_write_one_row_per_trial_and_set(api: Api, fetches: int) -> None:
    world = await _world(api, candidate=GOOD)
    await record(api, world)
    boards = await asyncio.gather(*(_scoreboard(api, world) for _ in range(fetches)))
    assert all(board == boards[0] for board in boards)
    assert _rows_in_db(api, world) == 2


async def test_approving_a_candidate_must_acknowledge_the_live_regressions(api: Api) -> None:
    world = await _world(api, candidate=BAD)
    await record(api, world)
    live = list(judge_untrained([stored()], TABLE_I, BAD).regressions)
    assert live  # the bad candidate is worse on the live trial
    refused = await approve(api, world, None)
    assert refused.status_code == 409, refused.text
    with api.db() as s:  # the set's own verdict, judged by that attempt (kept)
        own = list(s.get_one(ThresholdSetRow, world.candidate_id).metrics["approve_despite"])
    live_phrases = [LIVE_PREFIX + p for p in live]
    assert all(p in refused.json()["detail"] for p in live_phrases)
    only_own = await approve(api, world, own)
    assert only_own.status_code == 409, only_own.text
    assert LIVE_PREFIX + live[0] in only_own.json()["detail"]
    approved = await approve(api, world, own + live_phrases)
    assert approved.status_code == 200, approved.text
    assert approved.json()["status"] == "approved"
    assert all(p in approved.json()["meaning"] for p in live_phrases)
    with api.db() as s:
        entry = s.scalars(
            select(AuditEventRow).where(
                AuditEventRow.action == "threshold_set.approved",
                AuditEventRow.entity_id == str(world.candidate_id),
            )
        ).one()
        assert entry.after is not None
        assert entry.after["live_regressions"] == live
        assert entry.after["despite"] == own + live_phrases


async def test_a_candidate_offered_live_and_by_its_verdict_is_approved_as_it_is(api: Api) -> None:
    world = await _world(api, candidate=GOOD)
    await record(api, world)
    approved = await approve(api, world, None)
    assert approved.status_code == 200, approved.text
    # The candidate is the approved set now; the ended run's board still compares it with
    # the set the device ran during the run (here the Table I defaults): its live proof.
    board = await _scoreboard(api, world)
    assert board["approved"] == {"set_id": None, "version": None}
    assert board["candidate"]["set_id"] == world.candidate_id
    approved_row, candidate_row = board["trials"][0]["rows"]
    assert numbers(approved_row) == expected_row(stored(), TABLE_I)
    assert numbers(candidate_row) == expected_row(stored(), GOOD)
    assert numbers(approved_row) != numbers(candidate_row)
    assert np.isclose(board["unseen"]["approved"]["wrong_mode_s"], approved_row["wrong_mode_s"])
