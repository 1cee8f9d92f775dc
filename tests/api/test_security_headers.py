"""Headers every answer carries (issue 17, low findings): nosniff, no framing, no server banner.

JSON and CSV answers had no ``X-Content-Type-Options: nosniff``, ``report.html`` had no
``frame-ancestors``, and ``exotune serve`` sent ``server: uvicorn``.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from exotune.server.settings import Settings

from .factories import make_subject, make_token, make_user
from .helpers import API, Api, bearer
from .test_live_server import _env, _free_port, running_server


@pytest.mark.anyio
async def test_every_answer_says_nosniff_json_refusals_and_downloads_alike(api: Api) -> None:
    with api.db() as s:
        observer = bearer(make_token(s, make_user(s, role="observer")))
        subject_id = make_subject(s, code="HDR-1").id
    answers = [
        await api.client.get(f"{API}/subjects", headers=observer),  # JSON
        await api.client.get(f"{API}/subjects"),  # 401
        await api.client.get(f"{API}/subjects/999999", headers=observer),  # 404
        await api.client.get(f"{API}/cohort.csv", headers=observer),  # a download
        await api.client.post(
            f"{API}/subjects", content=b"x" * (api.app.state.settings.max_body_bytes + 1)
        ),  # 413 from the body limit, before any route
        await api.client.get("/healthz"),
        await api.client.get(f"{API}/subjects/{subject_id}/report.html", headers=observer),
    ]
    assert [a.status_code for a in answers] == [200, 401, 404, 200, 413, 200, 200]
    assert [a.headers.get("x-content-type-options") for a in answers] == ["nosniff"] * 7
    assert all(len(a.headers.get_list("x-content-type-options")) == 1 for a in answers)


@pytest.mark.anyio
async def test_the_report_cannot_be_framed_by_another_site(api: Api) -> None:
    with api.db() as s:
        observer = bearer(make_token(s, make_user(s, role="observer")))
        subject_id = make_subject(s, code="HDR-2").id
    page = await api.client.get(f"{API}/subjects/{subject_id}/report.html", headers=observer)
    assert page.status_code == 200
    assert "frame-ancestors 'none'" in page.headers["content-security-policy"]


def test_exotune_serve_sends_no_server_banner(tmp_path: Path) -> None:
    env = _env(Settings(data_dir=tmp_path / "data"), _free_port())
    with running_server(env) as (client, _output):
        answer = client.get("/healthz")
    assert answer.status_code == 200
    assert "server" not in answer.headers
    assert answer.headers["x-content-type-options"] == "nosniff"
