"""The server's clock as seen from the device: NTP-style offset over ``GET /api/v1/time``.

One exchange: the device notes its time ``t_send``, asks the server, notes ``t_recv``; the
server's answer ``server_time_s`` was read somewhere in between, so the offset is
``server_time_s − (t_send + t_recv) / 2`` with an error of at most half the round trip.
Of several exchanges the one with the smallest round trip wins (it bounds the error best).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import httpx

#: A clock in UNIX seconds; the device's own, so tests can give it an error.
LocalClock = Callable[[], float]

TIME_PATH = "/api/v1/time"
RETRY_START_S = 0.5
RETRY_MAX_S = 30.0


@dataclass(frozen=True, slots=True)
class Exchange:
    """One round trip: local send time, the server's time, local receive time (all s)."""

    t_send_s: float
    server_time_s: float
    t_recv_s: float

    @property
    def rtt_s(self) -> float:
        """Round-trip time."""
        return self.t_recv_s - self.t_send_s

    @property
    def offset_s(self) -> float:
        """Server time minus local time at the midpoint of the exchange."""
        return self.server_time_s - (self.t_send_s + self.t_recv_s) / 2.0


@dataclass(frozen=True, slots=True)
class OffsetEstimate:
    """The estimated offset (server − local), the round trip it came from, and when."""

    offset_s: float
    rtt_s: float
    at_local_s: float
    exchanges: int

    @property
    def error_bound_s(self) -> float:
        """The offset's error is at most half the winning round trip."""
        return self.rtt_s / 2.0


def best_offset(exchanges: Sequence[Exchange]) -> OffsetEstimate:
    """The offset of the exchange with the smallest round trip (ties: the earliest)."""
    valid = [e for e in exchanges if e.rtt_s >= 0 and math.isfinite(e.server_time_s)]
    if not valid:
        raise ValueError("no valid clock exchange (every round trip was negative or broken)")
    best = min(valid, key=lambda e: e.rtt_s)
    return OffsetEstimate(best.offset_s, best.rtt_s, best.t_recv_s, len(valid))


class ServerClock:
    """Estimates and holds the offset to the server; ``now()`` is server time.

    ``estimate()`` makes ``rounds`` exchanges; ``refresh_if_due()`` re-estimates every
    ``refresh_s`` and keeps the previous estimate when the server cannot be reached.
    """

    def __init__(
        self,
        http: httpx.Client,
        *,
        local_clock: LocalClock = time.time,
        rounds: int = 8,
        refresh_s: float = 60.0,
    ) -> None:
        if rounds < 1:
            raise ValueError("rounds must be at least 1")
        self._http = http
        self.local_clock = local_clock
        self.rounds = rounds
        self.refresh_s = refresh_s
        self._estimate: OffsetEstimate | None = None
        self._lock = threading.Lock()
        self._exchange_lock = threading.Lock()  # one estimate at a time, whichever thread
        self._failures = 0
        self._next_try_s = -math.inf

    @property
    def estimate_now(self) -> OffsetEstimate | None:
        """The current estimate, or None before the first successful one."""
        with self._lock:
            return self._estimate

    @property
    def offset_s(self) -> float | None:
        """Server minus local time, or None when not estimated yet."""
        current = self.estimate_now
        return None if current is None else current.offset_s

    def seed(self, estimate: OffsetEstimate) -> None:
        """Start from a remembered estimate (kept until a fresh one is made)."""
        with self._lock:
            if self._estimate is None:
                self._estimate = estimate

    def exchange(self) -> Exchange:
        """One round trip to ``GET /api/v1/time``; raises httpx errors."""
        t_send = self.local_clock()
        response = self._http.get(TIME_PATH)
        t_recv = self.local_clock()
        response.raise_for_status()
        server_time = float(response.json()["server_time_s"])
        return Exchange(t_send, server_time, t_recv)

    def estimate(self) -> OffsetEstimate:
        """Make ``rounds`` exchanges and keep the best; raises httpx errors if none worked."""
        with self._exchange_lock:
            exchanges: list[Exchange] = []
            error: Exception | None = None
            for _ in range(self.rounds):
                try:
                    exchanges.append(self.exchange())
                except (httpx.HTTPError, KeyError, TypeError, ValueError) as exc:
                    error = exc
                    if isinstance(exc, httpx.TransportError):
                        break  # the server is not there; do not wait out every round
            if not exchanges:
                assert error is not None
                self._failures += 1
                wait_s = min(RETRY_MAX_S, RETRY_START_S * 2.0 ** (self._failures - 1))
                self._next_try_s = self.local_clock() + wait_s
                raise error
            found = best_offset(exchanges)
            self._failures = 0
            with self._lock:
                self._estimate = found
            return found

    def refresh_if_due(self) -> OffsetEstimate | None:
        """Re-estimate when the last estimate is older than ``refresh_s``; keep it on failure.

        After a failure the next attempt waits 0.5 s, doubling to 30 s.
        """
        current = self.estimate_now
        now = self.local_clock()
        if current is not None and now - current.at_local_s < self.refresh_s:
            return current
        if now < self._next_try_s:
            return current
        try:
            return self.estimate()
        except (httpx.HTTPError, KeyError, TypeError, ValueError):
            return current

    def to_server(self, local_s: float) -> float:
        """A local time in the server's time base (unchanged before the first estimate)."""
        offset = self.offset_s
        return local_s + (offset or 0.0)

    def now(self) -> float:
        """Server time now, as well as the device knows it."""
        return self.to_server(self.local_clock())
