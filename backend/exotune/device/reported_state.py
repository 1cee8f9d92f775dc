"""The device's reported state: ``POST /api/v1/device/state/reported`` (contract §2).

Sent when something changed (a document applied or rejected, the recording trial) and
every ``every_s`` anyway (the server shows a device as online when seen within 90 s); a
failed report is retried with back-off. Times are server time, computed once per event so
that a later clock re-estimate does not make the same event look new to the server.
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from typing import Any

import httpx

from .applier import Applied, Rejection, ThresholdApplier
from .clock import ServerClock
from .twin import REPORTED_PATH, detail_of, iso
from .uploader import backoff_s

MAX_REASON_CHARS = 1000  # the server's limit


class StateReporter:
    """Builds and sends the reported state of one device."""

    def __init__(
        self,
        http: httpx.Client,
        *,
        applier: ThresholdApplier,
        clock: ServerClock,
        firmware: str,
        every_s: float,
        rng: random.Random,
        on_problem: Callable[[str], object],
        dead_letters: Callable[[], int] | None = None,
    ) -> None:
        self.http = http
        self.dead_letters = dead_letters
        self.applier = applier
        self.clock = clock
        self.firmware = firmware
        self.every_s = every_s
        self.rng = rng
        self.on_problem = on_problem
        self.due = True
        self.problem: str | None = None
        self._failures = 0
        self._next_at = 0.0
        self._applied_at: tuple[Applied, str] | None = None
        self._rejected_at: tuple[Rejection, str] | None = None

    def _applied_stamp(self, record: Applied) -> str:
        if self._applied_at is None or self._applied_at[0] is not record:
            self._applied_at = (record, iso(self.clock.to_server(record.applied_at_local_s)))
        return self._applied_at[1]

    def _rejected_stamp(self, rejection: Rejection) -> str:
        if self._rejected_at is None or self._rejected_at[0] is not rejection:
            self._rejected_at = (rejection, iso(self.clock.to_server(rejection.at_local_s)))
        return self._rejected_at[1]

    def body(self, *, recording_trial_id: int | None) -> dict[str, Any]:
        """The report (docs/device-channel.md, section 2)."""
        history = self.applier.history
        last = history[-1] if history else None
        rejection = self.applier.last_rejection
        return {
            "applied_version": None if last is None else last.version,
            "applied_document_hash": None if last is None else last.document_hash,
            "applied_at": None if last is None else self._applied_stamp(last),
            "recording_trial_id": recording_trial_id,
            "firmware": self.firmware,
            "battery_pct": None,
            "rejected": None
            if rejection is None
            else {
                "version": rejection.version,
                "reason": rejection.reason[:MAX_REASON_CHARS],
                "at": self._rejected_stamp(rejection),
            },
            "clock_offset_s": self.clock.offset_s,
            "dead_letter_chunks": None if self.dead_letters is None else self.dead_letters(),
            "exploration": self._exploration(),
        }

    def _exploration(self) -> dict[str, Any] | None:
        """The single-trial document held now or last, and where it is in its life."""
        found = self.applier.exploration
        if found is None:
            return None
        accepted = found.single.accepted

        def at(local_s: float | None) -> str | None:
            return None if local_s is None else iso(self.clock.to_server(local_s))

        return {
            "trial_id": found.trial_id,
            "threshold_set_id": accepted.document.get("threshold_set_id"),
            "document_hash": accepted.hash,
            "status": found.status.value,
            "applied_at": at(found.applied_at_local_s),
            "ended_at": at(found.ended_at_local_s),
            "end_reason": None if found.end_reason is None else found.end_reason[:MAX_REASON_CHARS],
        }

    def send(self, *, recording_trial_id: int | None, timeout_s: float | None = None) -> bool:
        """POST the report now; True when the server took it."""
        self.due = False
        body = self.body(recording_trial_id=recording_trial_id)
        try:
            if timeout_s is None:
                response = self.http.post(REPORTED_PATH, json=body)
            else:
                response = self.http.post(REPORTED_PATH, json=body, timeout=timeout_s)
        except httpx.HTTPError as exc:
            problem: str | None = f"{type(exc).__name__}: {exc}"
        else:
            problem = None if response.status_code == 200 else detail_of(response)
        if problem is not None:
            self.due = True
            if problem != self.problem:
                self.on_problem(f"cannot report the state: {problem}")
        self.problem = problem
        return problem is None

    def maybe_send(self, *, recording_trial_id: int | None) -> None:
        """Send when due (unless backing off after a failure) or every ``every_s``."""
        now = time.monotonic()
        urgent = self.due and self._failures == 0
        if now < self._next_at and not urgent:
            return
        if self.send(recording_trial_id=recording_trial_id):
            self._failures = 0
            self._next_at = now + self.every_s
        else:
            self._failures += 1
            self._next_at = now + backoff_s(self._failures, self.rng)
