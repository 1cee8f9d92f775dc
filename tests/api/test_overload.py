"""Overloaded ingestion: 429 (device too fast) and 503 (server or database busy), nothing stored.

Every refusal carries ``Retry-After``; the re-send after it stores the chunk exactly once.
The busy database is real: another connection holds the write lock (SQLite) or a lock on
the devices table (PostgreSQL) while the upload runs.
"""

from __future__ import annotations

import asyncio
import sqlite3
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, func, select, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import OperationalError

from exotune.server.db.models import DeviceRow, SampleChunkRow
from exotune.server.services.overload import is_retryable
from exotune.server.settings import Settings

from .factories import make_device, make_recording_trial, make_token, make_user
from .helpers import API, Api, bearer, serving

pytestmark = pytest.mark.anyio


def chunk(seq: int) -> dict[str, Any]:
    """A small valid JSON chunk, different for every seq."""
    return {
        "t0": seq * 0.05,
        "sample_rate_hz": 100.0,
        "thigh_angle_deg": [10.0 + seq, 11.0, 12.0],
        "grf": [1.0, 1.0, 1.0],
    }


def recording_trial(api: Api) -> tuple[str, dict[str, str]]:
    """The chunk URL prefix of a recording trial and its device's headers."""
    with api.db() as s:
        device, token = make_device(s)
        user = make_user(s)
        trial = make_recording_trial(s, device=device, user=user)
        return f"{API}/device/trials/{trial.id}/chunks", bearer(token)


def stored(api: Api, seq: int) -> int:
    """How many chunks are stored under ``seq`` (in any trial)."""
    with api.db() as s:
        return s.scalar(select(func.count()).where(SampleChunkRow.seq == seq)) or 0


def assert_refused(response: httpx.Response, status: int, words: str) -> int:
    """A refusal in the API's error shape, with a Retry-After; return its seconds."""
    assert response.status_code == status, response.text
    detail = response.json()["detail"]
    assert words in detail
    assert "nothing was stored" in detail
    assert detail.endswith(".")
    retry_after = int(response.headers["Retry-After"])
    assert retry_after >= 1
    return retry_after


@contextmanager
def write_lock_held(settings: Settings) -> Iterator[None]:
    """Another connection holds a lock every chunk write needs, until the block ends."""
    url = settings.effective_database_url
    if url.startswith("sqlite"):
        blocker = sqlite3.connect(make_url(url).database or "", isolation_level=None)
        blocker.execute("BEGIN EXCLUSIVE")
        try:
            yield
        finally:
            blocker.execute("ROLLBACK")
            blocker.close()
        return
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            # Reads (authentication) go on; the chunk write's UPDATE of its device waits.
            conn.execute(text("LOCK TABLE devices IN EXCLUSIVE MODE"))
            try:
                yield
            finally:
                conn.rollback()
    finally:
        engine.dispose()


async def test_a_device_over_its_rate_gets_429_then_stores_after_retry_after(
    settings: Settings,
) -> None:
    limited = settings.model_copy(update={"ingest_max_chunks_per_s_per_device": 1.0})
    async with serving(limited) as api:
        url, device = recording_trial(api)
        answers = []
        for seq in range(20):  # the bucket holds one chunk and refills one a second
            response = await api.client.put(f"{url}/{seq}", json=chunk(seq), headers=device)
            answers.append(response.status_code)
            if response.status_code != 201:
                break
        assert answers[0] == 201
        refused_seq = len(answers) - 1
        retry_after = assert_refused(response, 429, "faster than 1 per second")
        assert stored(api, refused_seq) == 0

        await asyncio.sleep(retry_after + 0.05)  # a device waits at least Retry-After
        again = await api.client.put(
            f"{url}/{refused_seq}", json=chunk(refused_seq), headers=device
        )
        assert again.status_code == 201, again.text
        assert stored(api, refused_seq) == 1


async def test_beyond_the_inflight_limit_503_at_once_then_the_retry_stores_once(
    settings: Settings,
) -> None:
    tight = settings.model_copy(update={"ingest_max_inflight": 1, "ingest_lock_timeout_s": 60.0})
    async with serving(tight) as api:
        url, device = recording_trial(api)
        with write_lock_held(tight):
            uploads = {
                asyncio.ensure_future(
                    api.client.put(f"{url}/{seq}", json=chunk(seq), headers=device)
                ): seq
                for seq in (0, 1)
            }
            # One upload holds the only slot, waiting for the lock; the other is refused
            # without waiting (the lock is held until the refusal has arrived).
            done, pending = await asyncio.wait(uploads, return_when=asyncio.FIRST_COMPLETED)
            (first,) = done
            assert_refused(first.result(), 503, "1 chunk uploads are in progress")
            refused_seq = uploads[first]
            assert stored(api, refused_seq) == 0
        (waiting,) = pending
        assert (await waiting).status_code == 201
        resent = await api.client.put(
            f"{url}/{refused_seq}", json=chunk(refused_seq), headers=device
        )
        assert resent.status_code == 201, resent.text
        assert stored(api, 0) == stored(api, 1) == 1


async def test_a_locked_database_is_503_and_writes_nothing(settings: Settings) -> None:
    short = settings.model_copy(update={"ingest_lock_timeout_s": 0.2})
    async with serving(short) as api:
        url, device = recording_trial(api)
        with write_lock_held(short):
            response = await api.client.put(f"{url}/0", json=chunk(0), headers=device)
            assert_refused(response, 503, "database is busy")
        assert stored(api, 0) == 0
        with api.db() as s:  # nothing half-written: the device's last_seen_at neither
            assert s.scalar(select(DeviceRow.last_seen_at)) is None

        resent = await api.client.put(f"{url}/0", json=chunk(0), headers=device)
        assert resent.status_code == 201, resent.text
        assert stored(api, 0) == 1
        again = await api.client.put(f"{url}/0", json=chunk(0), headers=device)
        assert again.status_code == 200


def test_only_passing_database_failures_count_as_busy() -> None:
    def sqlite_error(message: str) -> OperationalError:
        return OperationalError("INSERT …", {}, sqlite3.OperationalError(message))

    assert is_retryable(sqlite_error("database is locked"))
    assert not is_retryable(sqlite_error("no such table: sample_chunks"))  # a bug: 500
    assert not is_retryable(ValueError("database is locked"))


async def test_a_locked_database_is_503_on_any_write(tmp_path: Path) -> None:
    # Not only chunk uploads: a write that waited out SQLite's busy timeout (10 s) is a
    # 503 to retry with nothing written, not a 500.
    settings = Settings(data_dir=tmp_path / "data")
    async with serving(settings) as api:
        with api.db() as s:
            admin = bearer(make_token(s, make_user(s, role="admin")))
        with write_lock_held(settings):
            response = await api.client.post(
                "/api/v1/subjects", json={"code": "S-LOCK", "exo_model": "ewalk"}, headers=admin
            )
        assert response.status_code == 503, response.text
        assert response.headers["Retry-After"] == "1"
        assert "database is busy" in response.json()["detail"]
        assert "nothing was stored" in response.json()["detail"]
        again = await api.client.post(
            "/api/v1/subjects", json={"code": "S-LOCK", "exo_model": "ewalk"}, headers=admin
        )
        assert again.status_code == 201, again.text
