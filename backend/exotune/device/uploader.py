"""Sends the spool to the server, oldest first, until every chunk is acknowledged.

``PUT /api/v1/device/trials/{trial_id}/chunks/{seq}`` (docs/api.md). The server is
idempotent by content hash, so re-sending after a lost acknowledgement is safe (``200``).

=====================  ============================================================
answer                 what the uploader does
=====================  ============================================================
201, 200               acknowledged: the chunk is deleted from the spool
429, 503, 507          wait ``Retry-After`` (plus up to 20 % jitter), re-send
409, 422, 403, 404,    refused for good (another chunk under that seq, a stopped
413, 415               trial, a bad body, a trial of another device): dead letter
401, other 5xx,        back off exponentially with jitter (0.5 s doubling to 30 s)
network errors         and re-send; the chunk stays first in line
=====================  ============================================================
"""

from __future__ import annotations

import logging
import random
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import httpx

from .chunks import IN_FORCE_HEADER
from .spool import Spool, SpooledChunk

log = logging.getLogger(__name__)
DEAD_STATUSES = frozenset({403, 404, 409, 413, 415, 422})
RETRY_AFTER_STATUSES = frozenset({429, 503, 507})  # 507: the server's disk is full
BACKOFF_START_S = 0.5
BACKOFF_MAX_S = 30.0


class Outcome(StrEnum):
    """What one send attempt came to."""

    ACKNOWLEDGED = "acknowledged"
    DEAD = "dead"
    RETRY_AFTER = "retry_after"  # the server asked to wait
    BACKOFF = "backoff"  # a network error or an unexpected answer


@dataclass(frozen=True, slots=True)
class Attempt:
    """One send: the outcome, the HTTP status (None: no answer), detail, and the wait."""

    chunk: SpooledChunk
    outcome: Outcome
    status: int | None
    detail: str
    wait_s: float = 0.0


@dataclass
class UploadStats:
    """Counters of an uploader (read by status displays)."""

    acknowledged: int = 0
    created: int = 0
    duplicates: int = 0
    dead: int = 0
    retries: int = 0
    last_error: str | None = None
    last_attempts: list[Attempt] = field(default_factory=list)


def backoff_s(failures: int, rng: random.Random) -> float:
    """Wait after ``failures`` consecutive failures: 0.5 s doubling to 30 s, equal jitter."""
    ceiling = min(BACKOFF_MAX_S, BACKOFF_START_S * 2.0 ** max(failures - 1, 0))
    return ceiling / 2 + rng.uniform(0.0, ceiling / 2)


def retry_after_s(response: httpx.Response, rng: random.Random) -> float:
    """The server's ``Retry-After`` (seconds; 1 if absent or unreadable) plus 0–20 % jitter."""
    return jittered(response.headers.get("Retry-After", "1"), rng)


def jittered(retry_after: object, rng: random.Random) -> float:
    """A ``Retry-After`` of seconds (1 if unreadable) plus 0–20 % jitter."""
    try:
        base = max(float(str(retry_after)), 0.0)
    except ValueError:
        base = 1.0
    return base + rng.uniform(0.0, 0.2 * max(base, 0.5))


def _server_detail(response: httpx.Response) -> str | None:
    """The exotune server's ``detail`` sentence, or None for any other body (e.g. a proxy's)."""
    try:
        body = response.json()
    except ValueError:
        return None
    detail = body.get("detail") if isinstance(body, dict) else None
    return detail if isinstance(detail, str) else None


def _detail(response: httpx.Response) -> str:
    detail = _server_detail(response)
    return detail if detail is not None else (response.text[:500] or response.reason_phrase)


def record(stats: UploadStats, attempt: Attempt) -> None:
    """Count ``attempt`` in ``stats`` (any transport's uploader: PUT, stream, MQTT)."""
    if attempt.outcome is Outcome.ACKNOWLEDGED:
        stats.acknowledged += 1
        if attempt.status == 201:
            stats.created += 1
        else:
            stats.duplicates += 1
    elif attempt.outcome is Outcome.DEAD:
        stats.dead += 1
        chunk = attempt.chunk
        stats.last_error = (
            f"chunk {chunk.seq} of trial {chunk.trial_id} refused ({attempt.status}): "
            f"{attempt.detail}"
        )
    else:
        stats.retries += 1
        stats.last_error = (
            f"{attempt.status or 'no answer'}: {attempt.detail}"
            f" (re-sending in {attempt.wait_s:.1f} s)"
        )
    stats.last_attempts = [*stats.last_attempts[-19:], attempt]


class Uploader:
    """Drains a spool over one httpx client (whose base URL and device token are set)."""

    def __init__(
        self,
        http: httpx.Client,
        spool: Spool,
        *,
        rng: random.Random | None = None,
        sleep: Callable[[float], object] | None = None,
        on_attempt: Callable[[Attempt], object] | None = None,
    ) -> None:
        self.http = http
        self.spool = spool
        self.rng = rng or random.Random()
        self._stop = threading.Event()
        self._sleep = sleep or self._stop.wait
        self.on_attempt = on_attempt
        self.stats = UploadStats()
        self._failures = 0

    def stop(self) -> None:
        """Ask ``run`` to return (after the request in flight)."""
        self._stop.set()

    @property
    def stopped(self) -> bool:
        """True once ``stop()`` was called."""
        return self._stop.is_set()

    def wait(self, seconds: float) -> None:
        """Wait (cut short by ``stop()``, unless the sleep was replaced)."""
        self._sleep(seconds)

    def send(self, chunk: SpooledChunk) -> Attempt:
        """One attempt to send ``chunk``; updates the spool by its outcome."""
        url = f"/api/v1/device/trials/{chunk.trial_id}/chunks/{chunk.seq}"
        headers = {"Content-Type": chunk.content_type}
        if chunk.in_force is not None:
            headers[IN_FORCE_HEADER] = chunk.in_force
        try:
            response = self.http.put(url, content=chunk.body, headers=headers)
        except httpx.HTTPError as exc:
            self._failures += 1
            message = f"{type(exc).__name__}: {exc}"
            self.spool.record_failure(chunk.id, message)
            return Attempt(
                chunk, Outcome.BACKOFF, None, message, backoff_s(self._failures, self.rng)
            )
        return self.judge(
            chunk,
            response.status_code,
            _detail(response),
            from_server=_server_detail(response) is not None,
            retry_after=response.headers.get("Retry-After", "1"),
        )

    def judge(
        self,
        chunk: SpooledChunk,
        status: int,
        detail: str,
        *,
        from_server: bool,
        retry_after: object = 1,
    ) -> Attempt:
        """Update the spool by an answer's status (the table above); the attempt it was.

        Refused for good only by the server itself (``from_server``): the same status from a
        proxy or a wrong base URL (no exotune ``detail``) is retried, never dead-lettered.
        """
        if status in (200, 201):
            self.spool.acknowledge(chunk.id)
            self._failures = 0
            return Attempt(chunk, Outcome.ACKNOWLEDGED, status, "")
        if status in DEAD_STATUSES and from_server:
            self.spool.dead_letter(chunk, status=status, detail=detail)
            return Attempt(chunk, Outcome.DEAD, status, detail)
        self.spool.record_failure(chunk.id, f"{status}: {detail}")
        if status in RETRY_AFTER_STATUSES:
            wait_s = jittered(retry_after, self.rng)
            return Attempt(chunk, Outcome.RETRY_AFTER, status, detail, wait_s)
        return self.failed(chunk, status, detail)

    def failed(self, chunk: SpooledChunk, status: int | None, detail: str) -> Attempt:
        """A failure to back off from (exponentially); the chunk stays first in line."""
        self._failures += 1
        wait_s = backoff_s(self._failures, self.rng)
        return Attempt(chunk, Outcome.BACKOFF, status, detail, wait_s)

    def count(self, attempt: Attempt) -> None:
        """Count an attempt in ``stats`` and tell ``on_attempt``."""
        record(self.stats, attempt)
        if self.on_attempt is not None:
            self.on_attempt(attempt)

    def run_once(self) -> Attempt | None:
        """Send the oldest chunk (if any) and wait as its outcome asks; return the attempt."""
        chunk = self.spool.oldest()
        if chunk is None:
            return None
        attempt = self.send(chunk)
        self.count(attempt)
        if attempt.wait_s > 0:
            self._sleep(attempt.wait_s)
        return attempt

    def run(self, *, idle_wait_s: float = 0.2) -> None:
        """Send until ``stop()``; with an empty spool wait for new chunks."""
        while not self._stop.is_set():
            try:
                if self.run_once() is None:
                    self.spool.wait_for_chunk(idle_wait_s)
            except Exception as exc:  # a spool or client error must not end the uploads
                self._failures += 1
                self.stats.last_error = f"uploader error: {type(exc).__name__}: {exc}"
                log.exception("uploading failed; retrying")
                self._sleep(backoff_s(self._failures, self.rng))
