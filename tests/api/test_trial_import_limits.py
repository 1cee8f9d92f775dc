"""Import limits through the API on SQLite and PostgreSQL (security review, session 10):
time unit mistakes, a GRF that float32 makes zero, a subject's body mass and height out of
any human range, and a cohort CSV that one unevaluable trial no longer breaks.

Before: epoch seconds read as ms imported as a 10 ms trial at 250 kHz (201); a subject of
1e-300 kg made a %BW GRF of zeros (201), whose evaluation then answered 422, and so did
GET /cohort.csv for the whole server.
"""

from __future__ import annotations

import csv
import io
from dataclasses import replace

import numpy as np
import pytest

from exotune.core.sim import simulate_cohort
from exotune.core.trialio import format_trial
from exotune.core.types import TRANSITIONS
from exotune.server.db.models import (
    AuditEventRow,
    SampleChunkRow,
    SubjectRow,
    TrialRow,
    VisitSessionRow,
)
from prosthesis_logs import MAPPING_TOML, opensim_walk, prosthesis_log

from .factories import count_rows, make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .trialdata import for_subject

TABLES = (SubjectRow, TrialRow, SampleChunkRow, AuditEventRow, VisitSessionRow)

pytestmark = pytest.mark.anyio


async def _session(
    api: Api, *, code: str = "P01", weight_kg: float | None = None
) -> tuple[dict[str, str], int, int]:
    """A clinician, a subject (its weight written as an older database may hold it), a session."""
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="clinician")))
        subject = make_subject(s, code=code, exo_model="ewalk")
        subject.weight_kg = weight_kg
        subject_id = subject.id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    return headers, subject_id, visit.json()["id"]


def _log() -> list[tuple[str, tuple[str, bytes]]]:
    return [("file", ("log.csv", prosthesis_log(opensim_walk()).text.encode()))]


def _mapping(*changes: tuple[str, str]) -> str:
    toml = MAPPING_TOML.replace('exo_model = "other"\n', "")
    for old, new in changes:
        assert old in toml
        toml = toml.replace(old, new, 1)
    return toml


def _counts(api: Api) -> dict[str, int]:
    with api.db() as s:
        return count_rows(s, *TABLES)


@pytest.mark.parametrize(
    ("unit", "hint"),
    [
        ("ms", "(250 kHz), faster than any gait recording (20 Hz to 5 kHz): is time.unit 's' "
         "rather than 'ms'?"),
        ("ns", "(250 GHz), faster than any gait recording (20 Hz to 5 kHz): is time.unit 's' "
         "rather than 'ns'?"),
    ],
)  # fmt: skip
async def test_epoch_seconds_declared_in_a_smaller_unit_are_refused(
    api: Api, unit: str, hint: str
) -> None:
    headers, _, session_id = await _session(api)
    url = f"{API}/sessions/{session_id}/trials/import"
    mapping = _mapping(('unit = "s" ', f'unit = "{unit}" '))
    before = _counts(api)
    response = await api.client.post(url, files=_log(), data={"mapping": mapping}, headers=headers)
    assert response.status_code == 422, response.text
    assert hint in response.json()["detail"]
    assert "column timestamp" in response.json()["detail"]
    assert _counts(api) == before
    dry = await api.client.post(
        url, files=_log(), data={"mapping": mapping, "dry_run": "true"}, headers=headers
    )
    assert dry.status_code == 200, dry.text
    (problem,) = dry.json()["files"][0]["problems"]
    assert problem["column"] == "timestamp"
    assert problem["message"].endswith(hint)


async def test_a_grf_scale_beyond_sane_bounds_is_422_naming_the_key(api: Api) -> None:
    headers, _, session_id = await _session(api)
    response = await api.client.post(
        f"{API}/sessions/{session_id}/trials/import",
        files=_log(),
        data={"mapping": _mapping(('unit = "N"', 'unit = "N"\nscale = 1e-50')), "dry_run": "true"},
        headers=headers,
    )
    assert response.status_code == 422, response.text
    assert response.json()["detail"].startswith(
        "The mapping is not valid: mapping key 'grf.unknown.scale': must be within 1e-09 to 1e+09"
    )


async def test_a_stored_body_mass_that_makes_the_grf_zero_is_refused(api: Api) -> None:
    # A subject whose weight was written before weight_kg had a range (or by a bundle of then).
    headers, _, session_id = await _session(api, weight_kg=1e-300)
    url = f"{API}/sessions/{session_id}/trials/import"
    mapping = _mapping(('unit = "N"', 'unit = "%BW"'))
    before = _counts(api)
    response = await api.client.post(url, files=_log(), data={"mapping": mapping}, headers=headers)
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert "the GRF becomes 0 after unit %BW of a body mass of 1e-300 kg" in detail
    assert "the subject's weight_kg" in detail
    assert _counts(api) == before


@pytest.mark.parametrize(
    ("field", "value", "needs"),
    [
        ("weight_kg", 1e-300, "greater than or equal to 2"),
        ("weight_kg", 0.001, "greater than or equal to 2"),
        ("weight_kg", 501, "less than or equal to 500"),
        ("height_cm", 1e-300, "greater than or equal to 40"),
        ("height_cm", 251, "less than or equal to 250"),
    ],
)
async def test_body_mass_and_height_have_human_ranges(
    api: Api, field: str, value: float, needs: str
) -> None:
    headers, subject_id, _ = await _session(api)
    patched = await api.client.patch(
        f"{API}/subjects/{subject_id}", json={field: value}, headers=headers
    )
    assert patched.status_code == 422, patched.text
    assert f"'{field}'" in patched.text
    assert needs in patched.text
    created = await api.client.post(
        f"{API}/subjects", json={"code": "P02", "exo_model": "ewalk", field: value}, headers=headers
    )
    assert created.status_code == 422, created.text
    fine = {"weight_kg": 2, "height_cm": 40}[field]
    ok = await api.client.patch(f"{API}/subjects/{subject_id}", json={field: fine}, headers=headers)
    assert ok.status_code == 200, ok.text


def _labelled_trial(code: str, *, zero_grf: bool = False) -> bytes:
    trial = simulate_cohort(1, seed=3, exo_model="ewalk", profile="mixed", n_trials=1)[0][1][0]
    core = trial.trial
    if zero_grf:  # what the %BW import of a 1e-300 kg subject stored before
        core = replace(core, grf=np.zeros_like(core.grf))
    return format_trial(for_subject(core, code)).encode()


async def test_one_trial_that_cannot_be_evaluated_does_not_break_the_cohort(api: Api) -> None:
    headers, _, session_id = await _session(api, code="CO-BAD")
    other_headers, _, other_session = await _session(api, code="CO-GOOD")
    url = f"{API}/sessions/{session_id}/trials/import"
    ids = []
    for name, zero in (("good.csv", False), ("zero.csv", True)):
        imported = await api.client.post(
            url, files={"file": (name, _labelled_trial("CO-BAD", zero_grf=zero))}, headers=headers
        )
        assert imported.status_code == 201, imported.text
        ids.append(imported.json()["trials"][0]["id"])
    imported = await api.client.post(
        f"{API}/sessions/{other_session}/trials/import",
        files={"file": ("good.csv", _labelled_trial("CO-GOOD"))},
        headers=other_headers,
    )
    assert imported.status_code == 201, imported.text
    good_id, zero_id = ids
    alone = await api.client.get(f"{API}/trials/{zero_id}/evaluation", headers=headers)
    assert alone.status_code == 422, alone.text

    response = await api.client.get(f"{API}/cohort.csv", headers=headers)
    assert response.status_code == 200, response.text
    rows = list(csv.DictReader(io.StringIO(response.text)))
    by = {(r["subject"], r["transition"]): r for r in rows}
    assert len(rows) == 2 * len(TRANSITIONS)
    for transition in TRANSITIONS:
        bad, good = by[("CO-BAD", transition.value)], by[("CO-GOOD", transition.value)]
        assert bad["trials"] == "2"
        assert bad["labelled_trials"] == "1"
        assert bad["skipped_trials"] == (
            f"trial {zero_id}: GRF never rises above zero: heel strikes cannot be detected"
        )
        assert good["skipped_trials"] == ""
        # The same recording, alone in each subject: the same counts and accuracy.
        for column in ("gt_transitions", "default_detected", "default_accuracy_pct"):
            assert bad[column] == good[column], (transition, column)
    kept = await api.client.get(f"{API}/trials/{good_id}/evaluation", headers=headers)
    assert kept.status_code == 200, kept.text
