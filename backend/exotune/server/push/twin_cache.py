"""The device twin's answers kept in memory: polling an unchanged twin costs no query.

A device asks for its state (``GET /device/state``) far more often than the state changes.
What the database said (the device a token belongs to, the signed desired state, the last
report) is kept here per device, ready to send: a poll of an unchanged twin is answered
from memory — a 304 without a query or a signature, a 200 by joining kept bytes with the
server's time.

An answer is kept with the device's stamp (:meth:`TwinHub.stamp`) from before its read and
used only while the stamp is unchanged. Every notification of the device changes it: this
process's routes after their commit, another process's through Redis (push/relay.py), and
every change anyone commits, read from the audit log each second (push/twin_watch.py: the
command line, a process without Redis). Answers also expire, after ``max_age_s``, so a
change that nothing reported is served within ``max_age_s`` anyway; one serving a
single-trial document after ``EXPLORATION_MAX_AGE_S`` and at its ``not_after``.

A token maps to its device with the stamp too: a rotated token (``device.token_rotated``
notifies the device) is checked against the database again, and refused.

Everything here runs on the event loop (no locks); the reads run in worker threads and
their results are put here back on the loop.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from datetime import datetime
from typing import Any

from ..db.base import utcnow
from ..services import audit
from ..services.reported_state import SEEN_RESOLUTION
from .hub import TwinHub

#: Kept tokens and answers, each, before the oldest go (a fleet is smaller than this).
MAX_ENTRIES = 100_000
#: How long a twin serving a single-trial (exploration) document is kept at most. Such a
#: document is served only while its set is still proposed and its grant in force; every
#: change of either is audited (and so heard of within a second), but the guard that
#: re-checks them on each read also covers a grant left in force behind the server's back:
#: re-read each second, it stops serving the document within a second of any change.
EXPLORATION_MAX_AGE_S = 1.0

Stamp = tuple[int, int]
#: The stamp of an answer that may predate a change: no device ever has it.
STALE: Stamp = (-1, -1)
_RESOLUTION_S = SEEN_RESOLUTION.total_seconds()


def _json(value: Any) -> bytes:
    """``value`` as JSONResponse renders it."""
    text = json.dumps(value, ensure_ascii=False, allow_nan=False, separators=(",", ":"))
    return text.encode("utf-8")


@dataclass(frozen=True)
class Served:
    """One device's twin as last read, ready to send (``GET /device/state``'s body)."""

    device_id: int
    stamp: Stamp  # the device's stamp before the read
    etag: str
    head: bytes  # ``{"device_serial":…,"desired":{…}``
    reported: bytes  # the last report, JSON (``null`` before the first)
    expires_at: float  # time.monotonic()

    @classmethod
    def of(
        cls,
        *,
        device_id: int,
        serial: str,
        desired: dict[str, Any],
        etag: str,
        reported: dict[str, Any] | None,
        valid_until: datetime | None,
        max_age_s: float,
    ) -> Served:
        """An answer read now (its stamp is set when it is kept: :meth:`TwinCache.keep`)."""
        age_s = max_age_s
        if valid_until is not None:  # a single-trial document: kept a second at most
            age_s = min(age_s, EXPLORATION_MAX_AGE_S, (valid_until - utcnow()).total_seconds())
        head = b'{"device_serial":' + _json(serial) + b',"desired":' + _json(desired)
        return cls(device_id, STALE, etag, head, _json(reported), time.monotonic() + age_s)

    def body(self) -> bytes:
        """The JSON body, with the server's time now (a device measures its clock by it)."""
        now = audit.format_time(utcnow()).encode("ascii")
        return b"".join(
            (self.head, b',"reported":', self.reported, b',"server_time":"', now, b'"}')
        )


class TwinCache:
    """Per device the last answer read; per token digest the device it belongs to."""

    def __init__(self, hub: TwinHub, *, max_age_s: float) -> None:
        self.hub = hub
        self.max_age_s = max_age_s
        self._devices: dict[str, tuple[int, Stamp]] = {}  # token digest → device, stamp
        self._served: dict[int, Served] = {}
        self._marked: dict[int, float] = {}  # device → when its last_seen_at was last stamped
        self._unmarked: set[int] = set()  # seen since, answered from memory: to stamp

    def device_of(self, digest: str) -> int | None:
        """The device this token digest was last found to belong to (not proof it still does)."""
        found = self._devices.get(digest)
        return None if found is None else found[0]

    def lookup(self, digest: str) -> Served | None:
        """The kept answer for this token, if the token and the answer are both still current."""
        found = self._devices.get(digest)
        if found is None:
            return None
        device_id, stamp = found
        if self.hub.stamp(device_id) != stamp:  # notified since: the token is checked again
            return None
        served = self._served.get(device_id)
        if served is None or served.stamp != stamp or time.monotonic() >= served.expires_at:
            return None
        return served

    def keep(self, digest: str, served: Served, *, stamp: Stamp | None) -> Served:
        """Keep ``served``, read when the device's stamp was ``stamp`` (None: not known).

        Kept only if the stamp is still the same: a notification during the read may mean
        that the read saw the state before the change. Then the answer is returned stamped
        ``STALE`` (a long-poll reads again at once), and only its token's device is kept, so
        that the next read knows the stamp to compare with.
        """
        current = self.hub.stamp(served.device_id)
        if stamp is None or stamp != current:
            _bounded_put(self._devices, digest, (served.device_id, STALE))
            return replace(served, stamp=STALE)
        served = replace(served, stamp=current)
        _bounded_put(self._devices, digest, (served.device_id, current))
        _bounded_put(self._served, served.device_id, served)
        return served

    def reported(self, device_id: int, report: dict[str, Any]) -> None:
        """The device reported ``report`` (stored): its kept answer shows it from now on."""
        served = self._served.get(device_id)
        if served is not None:
            self._served[device_id] = replace(served, reported=_json(report))

    def seen(self, device_id: int, *, stamped: bool = False) -> None:
        """The device polled now; ``stamped``: its read stamped ``last_seen_at`` already.

        A poll answered from memory leaves the stamp to :meth:`take_unstamped` (at most
        once per ``SEEN_RESOLUTION``, as a read does).
        """
        now = time.monotonic()
        if stamped:
            self._marked[device_id] = now
            self._unmarked.discard(device_id)
        elif now - self._marked.get(device_id, -_RESOLUTION_S) >= _RESOLUTION_S:
            self._marked[device_id] = now
            self._unmarked.add(device_id)
            if len(self._marked) > MAX_ENTRIES:
                del self._marked[next(iter(self._marked))]

    def take_unstamped(self) -> set[int]:
        """The devices seen since the last call whose ``last_seen_at`` is to be stamped."""
        taken, self._unmarked = self._unmarked, set()
        return taken

    def __len__(self) -> int:
        return len(self._served)


def _bounded_put(found: dict[Any, Any], key: Any, value: Any) -> None:
    found.pop(key, None)  # re-inserted: the newest
    found[key] = value
    while len(found) > MAX_ENTRIES:
        del found[next(iter(found))]
