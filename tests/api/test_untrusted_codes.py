"""Subject codes from outside, and the CSV files the server writes (issue 17, finding 3).

A subject whose code breaks the API's pattern can exist in a database that an older exotune
filled from a zip (``=HYPERLINK(…)``, a line break, ``../``): the tests make one by changing
a stored code directly. Its trial exports are refused with a 409 that says what to do, and
the cohort CSV neutralises every text cell a spreadsheet would run as a formula.
"""

from __future__ import annotations

import csv
import io

import pytest
from sqlalchemy import update

from exotune.server.db.models import SubjectRow, TrialRow

from .factories import count_rows, make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .trialdata import trial_csv

pytestmark = pytest.mark.anyio


async def _trial(api: Api, code: str) -> tuple[dict[str, str], int, int]:
    """A clinician's headers, and a subject ``code`` with one imported trial (ids)."""
    with api.db() as s:
        headers = bearer(make_token(s, make_user(s, role="clinician")))
        subject_id = make_subject(s, code=code).id
    visit = await api.client.post(
        f"{API}/sessions", json={"subject_id": subject_id}, headers=headers
    )
    assert visit.status_code == 201, visit.text
    imported = await api.client.post(
        f"{API}/sessions/{visit.json()['id']}/trials/import",
        files=[("file", ("t.csv", trial_csv(code, n=1500).encode()))],
        headers=headers,
    )
    assert imported.status_code == 201, imported.text
    return headers, subject_id, imported.json()["trials"][0]["id"]


def _recode(api: Api, subject_id: int, code: str) -> None:
    with api.db() as s:
        s.execute(update(SubjectRow).where(SubjectRow.id == subject_id).values(code=code))


@pytest.mark.parametrize("bad", ["A\r\nB", "../../../escaped", '=HYPERLINK("x","y")'])
@pytest.mark.parametrize("file_format", ["csv", "parquet"])
async def test_a_trial_of_a_badly_coded_subject_is_not_exported(
    api: Api, bad: str, file_format: str
) -> None:
    headers, subject_id, trial_id = await _trial(api, "GOOD-1")
    _recode(api, subject_id, bad)
    url = f"{API}/trials/{trial_id}/export.{file_format}"
    response = await api.client.get(url, headers=headers)
    assert response.status_code == 409, response.text
    detail = response.json()["detail"]
    assert f"PATCH /api/v1/subjects/{subject_id}" in detail
    assert "\n" not in detail
    assert "\r" not in detail
    _recode(api, subject_id, "GOOD-1")  # renamed: exported again
    response = await api.client.get(url, headers=headers)
    assert response.status_code == 200, response.text
    assert response.headers["content-disposition"] == (
        f'attachment; filename="GOOD-1_1-1.{file_format}"'
    )


FORMULAS = ['=HYPERLINK("http://x.example","y")', "+1+2", "-2+3", "@SUM(A1)", "\tTAB", "\rCR"]


async def test_cohort_cells_never_start_a_formula(api: Api) -> None:
    """OWASP's rule: a text cell starting with = + - @ tab or CR gets a leading '."""
    headers, subject_id, _ = await _trial(api, "PLAIN-1")
    with api.db() as s:
        ids = [make_subject(s, code=f"F-{n}").id for n in range(len(FORMULAS))]
    for subject, code in zip(ids, FORMULAS, strict=True):
        _recode(api, subject, code)
    response = await api.client.get(f"{API}/cohort.csv", headers=headers)
    assert response.status_code == 200, response.text
    rows = list(csv.DictReader(io.StringIO(response.text, newline="")))
    codes = {row["subject"] for row in rows}
    # A line break in a cell becomes the text \r (a lone CR would end the row).
    assert codes == {"PLAIN-1"} | {"'" + code.replace("\r", "\\r") for code in FORMULAS}
    s_w = next(r for r in rows if r["subject"] == "PLAIN-1" and r["transition"] == "S-W")
    assert s_w["default_threshold"] == "-4.32"  # a number stays a number
    delays = [r["default_mean_delay_s"] for r in rows if r["default_mean_delay_s"]]
    assert delays
    assert all(not d.startswith("'") for d in delays)
    for row in rows:
        for cell in row.values():
            assert cell[:1] not in ("=", "+", "@", "\t", "\r"), cell


async def test_a_trial_file_naming_a_bad_code_is_refused(api: Api) -> None:
    """The file's own subject line must be a code too, before it is compared."""
    headers, _, trial_id = await _trial(api, "GOOD-2")
    with api.db() as s:
        visit_id = s.get_one(TrialRow, trial_id).session_id
        before = count_rows(s, TrialRow)
    text = trial_csv("GOOD-2", n=1500).replace("# subject: GOOD-2", "# subject: =cmd|'/C calc'!A0")
    response = await api.client.post(
        f"{API}/sessions/{visit_id}/trials/import",
        files=[("file", ("t.csv", text.encode()))],
        headers=headers,
    )
    assert response.status_code == 422, response.text
    assert "is not a subject code (1 to 64 letters" in response.json()["detail"]
    with api.db() as s:
        assert count_rows(s, TrialRow) == before
