"""The MQTT uploader's outcome table, without a broker: what each acknowledgement does.

The same table as the PUT uploader's (device/uploader.py): 201/200 delete, 403/404/409/413/
415/422 dead-letter, 429/503/507 wait ``retry_after_s``, anything else backs off; a chunk is
published again after ``ack_timeout_s`` or a reconnect, and nothing but an acknowledgement
deletes it. The broker end to end: tests/device/test_mqtt_upload.py.
"""

from __future__ import annotations

import random
from pathlib import Path
from typing import Any

import pytest

from exotune.device.chunks import CONTENT_TYPE
from exotune.device.mqtt_uploader import MqttUploader, chunk_topic
from exotune.device.spool import Spool
from exotune.device.uploader import Outcome


class Published:
    """Stands in for paho's publish: records (topic, properties)."""

    def __init__(self) -> None:
        self.topics: list[str] = []
        self.properties: list[Any] = []

    def __call__(self, topic: str, _payload: bytes, *, qos: int, properties: Any) -> None:
        assert qos == 1
        self.topics.append(topic)
        self.properties.append(properties)


@pytest.fixture
def uploader(tmp_path: Path) -> Any:
    spool = Spool(tmp_path / "spool.sqlite")
    up = MqttUploader(
        "mqtt://127.0.0.1:1", serial="EW-1", spool=spool, rng=random.Random(0), window=4
    )
    up._client.publish = Published()  # type: ignore[method-assign]
    yield up
    spool.close()


def _spool(up: MqttUploader, n: int, *, in_force: str | None = None) -> None:
    for _ in range(n):
        up.spool.append(7, b"EXO1...", content_type=CONTENT_TYPE, n_samples=5, in_force=in_force)


def test_the_window_is_published_oldest_first_with_the_content_type(uploader: Any) -> None:
    _spool(uploader, 6, in_force='{"version": 3}')
    uploader.step(wait_s=0.01)
    published = uploader._client.publish
    assert published.topics == [chunk_topic("EW-1", 7, seq) for seq in range(4)]  # the window
    properties = published.properties[0]
    assert properties.ContentType == CONTENT_TYPE
    assert ("thresholds_in_force", '{"version": 3}') in properties.UserProperty
    uploader.step(wait_s=0.01)
    assert len(published.topics) == 4  # nothing acknowledged: nothing more in flight
    assert uploader.spool.pending_count() == 6  # the broker's PUBACK deletes nothing


@pytest.mark.parametrize(
    ("status", "outcome", "pending", "dead"),
    [
        (201, Outcome.ACKNOWLEDGED, 0, 0),
        (200, Outcome.ACKNOWLEDGED, 0, 0),
        (409, Outcome.DEAD, 0, 1),
        (422, Outcome.DEAD, 0, 1),
        (403, Outcome.DEAD, 0, 1),
        (503, Outcome.RETRY_AFTER, 1, 0),
        (429, Outcome.RETRY_AFTER, 1, 0),
        (500, Outcome.BACKOFF, 1, 0),
    ],
)
def test_each_acknowledgement_does_what_the_puts_answer_does(
    uploader: Any, status: int, outcome: Outcome, pending: int, dead: int
) -> None:
    _spool(uploader, 1)
    uploader.step(wait_s=0.01)
    uploader._acks.put(
        {"trial_id": 7, "seq": 0, "status": status, "message": "why", "retry_after_s": 2}
    )
    uploader.step(wait_s=0.01)
    (attempt,) = uploader.stats.last_attempts
    assert attempt.outcome is outcome
    assert (uploader.spool.pending_count(), uploader.spool.dead_letter_count()) == (pending, dead)
    if outcome is Outcome.RETRY_AFTER:
        assert 2.0 <= attempt.wait_s <= 2.4  # retry_after_s plus up to 20 %
    if pending:  # held back, then sent again
        uploader._hold_until = 0.0
        uploader.step(wait_s=0.01)
        assert uploader._client.publish.topics == [chunk_topic("EW-1", 7, 0)] * 2


def test_an_unacknowledged_chunk_is_sent_again_and_a_late_answer_is_ignored(
    uploader: Any,
) -> None:
    uploader.ack_timeout_s = 0.0
    _spool(uploader, 1)
    uploader.step(wait_s=0.01)
    uploader.step(wait_s=0.01)  # expired: backed off, not yet sent again
    assert uploader.stats.last_attempts[-1].outcome is Outcome.BACKOFF
    assert "no acknowledgement" in uploader.stats.last_error
    uploader._acks.put({"trial_id": 7, "seq": 0, "status": 201})  # the first send's, late
    uploader.step(wait_s=0.01)
    assert uploader.spool.pending_count() == 1  # not in flight any more: ignored
    uploader._hold_until = 0.0
    uploader.ack_timeout_s = 60.0
    uploader.step(wait_s=0.01)
    uploader._acks.put({"trial_id": 7, "seq": 0, "status": 200})  # the re-send's
    uploader.step(wait_s=0.01)
    assert uploader.spool.pending_count() == 0


def test_a_window_that_times_out_together_backs_off_once(uploader: Any) -> None:
    uploader.ack_timeout_s = 0.0
    _spool(uploader, 4)
    uploader.step(wait_s=0.01)  # four in flight
    uploader.step(wait_s=0.01)  # all four late at once
    late = [a for a in uploader.stats.last_attempts if a.outcome is Outcome.BACKOFF]
    assert len(late) == 4
    assert uploader._failures == 1  # one outage, not four failures: 0.25–0.5 s, not 2–4 s
    assert all(a.wait_s <= 0.5 for a in late)
