"""The timeline's comparison (issue 20) asked for what is not there, or not the trial's.

A second set of another subject is refused (it would draw one subject's thresholds over
another's trial), a missing one is a 404, and a trial of two or three samples still plots.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from exotune.server.db.models import ThresholdSetRow

from .factories import make_device, make_recording_trial, make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .trialdata import binary_chunk, trial_csv

pytestmark = pytest.mark.anyio
CODE = "SIM-001"


async def _trial(api: Api, *, n: int | None = None) -> tuple[dict[str, str], int, int]:
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=clinician
    )
    imported = await api.client.post(
        f"{API}/sessions/{visit.json()['id']}/trials/import",
        files={"file": ("t.csv", trial_csv(CODE, n=n).encode())},
        headers=clinician,
    )
    assert imported.status_code == 201, imported.text
    return clinician, subject_id, imported.json()["trials"][0]["id"]


def _set(api: Api, subject_id: int, status: str = "proposed") -> int:
    document = {"exo_model": "generic", "thresholds_deg": {}}
    with api.db() as s:
        row = ThresholdSetRow(
            subject_id=subject_id, version=1, status=status, document=document,
            source_method="manual",
        )  # fmt: skip
        s.add(row)
        s.flush()
        return row.id


async def _get(api: Api, trial_id: int, headers: dict[str, str], **query: Any) -> Any:
    return await api.client.get(
        f"{API}/plots/trials/{trial_id}/timeline", params=query, headers=headers
    )


async def test_a_set_of_another_subject_or_none_is_refused(api: Api) -> None:
    clinician, _subject, trial_id = await _trial(api)
    with api.db() as s:
        other = make_subject(s, code="SIM-OTHER").id
    foreign = _set(api, other)
    for query in (
        {"compare_threshold_set_id": foreign},
        {"compare_threshold_set_id": 2**40},
        {"compare_threshold_set_id": -1},
        {"threshold_set_id": foreign},
    ):
        answer = await _get(api, trial_id, clinician, **query)
        assert answer.status_code in (404, 422), (query, answer.text)  # 2**40: too large in PG
        assert "has no threshold set" in answer.json()["detail"] or "too large" in answer.text
        assert "SIM-OTHER" not in answer.text  # the other subject is not named
    both = await _get(api, trial_id, clinician, compare_threshold_set_id=1, compare_table_i=True)
    assert both.status_code in (404, 422), both.text


@pytest.mark.parametrize("n", [2, 3])  # one sample is refused at import
async def test_a_trial_of_two_or_three_samples_plots(api: Api, n: int) -> None:
    clinician, _subject, trial_id = await _trial(api, n=n)
    answer = await _get(api, trial_id, clinician, compare_table_i=True)
    assert answer.status_code in (200, 409), answer.text


async def test_a_rejected_set_beside_says_it_was_rejected(api: Api) -> None:
    clinician, subject_id, trial_id = await _trial(api)
    made = await api.client.post(
        f"{API}/subjects/{subject_id}/threshold-sets",
        json={"thresholds": {"W-SA": 65.0}},
        headers=clinician,
    )
    assert made.status_code == 201, made.text
    set_id = made.json()["id"]
    rejected = await api.client.post(
        f"{API}/threshold-sets/{set_id}/reject",
        json={"reason": "=HYPERLINK(1) too high"},
        headers=clinician,
    )
    assert rejected.status_code == 200, rejected.text
    answer = await _get(api, trial_id, clinician, compare_threshold_set_id=set_id)
    assert answer.status_code == 200, answer.text
    compare = answer.json()["layout"]["meta"]["compare"]
    assert compare["threshold_set"]["caption"].endswith("(rejected)")


async def test_a_trial_rich_in_nan_plots_or_is_refused_at_import(api: Api) -> None:
    with api.db() as s:
        clinician = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=CODE).id
    lines = trial_csv(CODE).splitlines()
    head = next(i for i, line in enumerate(lines) if line.startswith("time_s"))
    for i in range(head + 1, len(lines), 3):  # every third sample: θ and GRF unknown
        t, _theta, _grf, mode = lines[i].split(",")
        lines[i] = f"{t},nan,nan,{mode}"
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=clinician
    )
    imported = await api.client.post(
        f"{API}/sessions/{visit.json()['id']}/trials/import",
        files={"file": ("t.csv", ("\n".join(lines) + "\n").encode())},
        headers=clinician,
    )
    assert imported.status_code in (201, 422), imported.text
    if imported.status_code == 201:
        trial_id = imported.json()["trials"][0]["id"]
        answer = await _get(api, trial_id, clinician, compare_table_i=True)
        assert answer.status_code in (200, 409, 422), answer.text


@pytest.mark.parametrize("n", [1, 2])
async def test_a_streamed_trial_of_one_or_two_samples_plots(api: Api, n: int) -> None:
    with api.db() as s:
        user = make_user(s, role="clinician")
        headers = bearer(make_token(s, user))
        device, token = make_device(s)
        trial_id = make_recording_trial(s, device=device, user=user).id
    body = binary_chunk(1.0, 100.0, np.full(n, 5.0), np.full(n, 300.0))
    put = await api.client.put(
        f"{API}/device/trials/{trial_id}/chunks/0",
        content=body,
        headers={"Authorization": f"Bearer {token}", "Content-Type": "application/octet-stream"},
    )
    assert put.status_code == 201, put.text
    for query in ({}, {"compare_table_i": True}):
        answer = await _get(api, trial_id, headers, **query)
        # one sample is not yet a plot (409: the trial says 'no samples yet'); two are
        assert answer.status_code == (409 if n == 1 else 200), answer.text
