"""The twin's kept answers (push/twin_cache.py): used only while nothing may have changed."""

from __future__ import annotations

import asyncio
import json
import time
from datetime import datetime, timedelta

import pytest
from starlette.responses import JSONResponse

from exotune.server.db.base import utcnow
from exotune.server.push import twin_cache
from exotune.server.push.hub import TwinHub
from exotune.server.push.twin_cache import Served, TwinCache

pytestmark = pytest.mark.anyio


@pytest.fixture
def anyio_backend() -> str:
    """The hub runs on asyncio."""
    return "asyncio"


DESIRED = {"threshold_set": {"version": 3, "note": "ümlaut"}, "session_id": 7, "active_trial": None}


def _read(device_id: int = 1, **changes: object) -> Served:
    values: dict[str, object] = {
        "device_id": device_id,
        "serial": f"EW-{device_id:04d}",
        "desired": DESIRED,
        "etag": f'"etag-{device_id}"',
        "reported": None,
        "valid_until": None,
        "max_age_s": 60.0,
    }
    return Served.of(**(values | changes))  # type: ignore[arg-type]


async def _cache() -> TwinCache:
    hub = TwinHub()
    hub.start(asyncio.get_running_loop())
    return TwinCache(hub, max_age_s=60.0)


async def test_a_kept_answer_is_used_until_the_device_is_notified() -> None:
    cache = await _cache()
    stamp = cache.hub.stamp(1)
    cache.keep("digest-1", _read(1), stamp=stamp)
    cache.keep("digest-2", _read(2), stamp=cache.hub.stamp(2))
    found = cache.lookup("digest-1")
    assert found is not None
    assert found.etag == '"etag-1"'
    cache.hub.notify([1])
    assert cache.lookup("digest-1") is None  # the token is checked again, the twin read again
    assert cache.device_of("digest-1") == 1  # … with the stamp from before that read
    assert cache.lookup("digest-2") is not None  # another device's answer stays


async def test_every_device_is_read_again_after_wake_all() -> None:
    cache = await _cache()
    cache.keep("digest-1", _read(1), stamp=cache.hub.stamp(1))
    cache.hub.wake_all()
    assert cache.lookup("digest-1") is None


async def test_a_read_during_which_the_device_was_notified_is_not_kept() -> None:
    cache = await _cache()
    before = cache.hub.stamp(1)
    cache.hub.notify([1])  # a change committed while the read ran: it may predate it
    served = cache.keep("digest-1", _read(1), stamp=before)
    assert served.etag == '"etag-1"'  # answered
    assert served.stamp == twin_cache.STALE  # a long-poll looks again at once
    assert served.stamp != cache.hub.stamp(1)
    assert cache.lookup("digest-1") is None  # not kept
    assert cache.device_of("digest-1") == 1  # the next read knows whose stamp to take
    assert cache.keep("digest-2", _read(2), stamp=None).stamp == twin_cache.STALE
    assert cache.lookup("digest-2") is None
    again = cache.keep("digest-1", _read(1), stamp=cache.hub.stamp(1))
    assert again.stamp == cache.hub.stamp(1)
    assert cache.lookup("digest-1") == again


async def test_an_answer_expires_with_its_age_and_its_single_trial_document() -> None:
    cache = await _cache()
    cache.keep("digest-1", _read(1, max_age_s=0.0), stamp=cache.hub.stamp(1))
    assert cache.lookup("digest-1") is None
    ending = utcnow() + timedelta(seconds=0.2)
    cache.keep("digest-2", _read(2, valid_until=ending), stamp=cache.hub.stamp(2))
    assert cache.lookup("digest-2") is not None
    await asyncio.sleep(0.3)
    assert cache.lookup("digest-2") is None  # the grant's not_after passed: read again
    later = utcnow() + timedelta(hours=1)  # a single-trial document: re-checked each second
    kept = cache.keep("digest-3", _read(3, valid_until=later), stamp=cache.hub.stamp(3))
    assert kept.expires_at - time.monotonic() <= twin_cache.EXPLORATION_MAX_AGE_S


async def test_the_body_is_what_json_response_renders_with_the_time_now() -> None:
    report = {"battery_pct": 50.0, "firmware": "é 1.0"}
    sent = _read(1, reported=report).body()
    now = json.loads(sent)["server_time"]
    expected = {"device_serial": "EW-0001", "desired": DESIRED, "reported": report}
    assert sent == JSONResponse(expected | {"server_time": now}).body
    assert abs((utcnow() - datetime.fromisoformat(now)).total_seconds()) < 5


async def test_a_report_replaces_the_kept_report_only() -> None:
    cache = await _cache()
    cache.keep("digest-1", _read(1), stamp=cache.hub.stamp(1))
    cache.reported(1, {"battery_pct": 12.0})
    cache.reported(2, {"battery_pct": 99.0})  # nothing kept for device 2: nothing to change
    found = cache.lookup("digest-1")
    assert found is not None
    assert json.loads(found.body())["reported"] == {"battery_pct": 12.0}
    assert json.loads(found.body())["desired"] == DESIRED
    assert len(cache) == 1


async def test_polls_answered_from_memory_are_stamped_once_per_resolution() -> None:
    cache = await _cache()
    cache.seen(1, stamped=True)  # its read stamped last_seen_at
    cache.seen(1)
    cache.seen(2)
    cache.seen(2)
    assert cache.take_unstamped() == {2}
    assert cache.take_unstamped() == set()


async def test_the_cache_is_bounded(monkeypatch: pytest.MonkeyPatch) -> None:
    cache = await _cache()
    monkeypatch.setattr(twin_cache, "MAX_ENTRIES", 3)
    for device_id in range(1, 6):
        cache.keep(f"digest-{device_id}", _read(device_id), stamp=cache.hub.stamp(device_id))
    assert len(cache) == 3
    assert cache.lookup("digest-1") is None  # the oldest went first
    assert cache.lookup("digest-5") is not None
