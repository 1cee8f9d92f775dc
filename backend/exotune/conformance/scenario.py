"""The kit's script: what it serves through the twin, in which order, and what it waits for.

1. Wait for the device's first twin request.
2. C1: serve a valid v1; wait for a report that applied it, with its exact document hash.
3. C2, C3, C5, C6, C10: serve each hostile document (versions 2–8, each newer than v1); wait
   for a new rejection in a report while the applied document stays the one before.
4. C4: serve a valid v10 (applied), then a valid older v9 and v1 itself again (rejected).
5. C7, C8: start the trial; the kit answers one chunk 503 after storing it and drops the
   connection after storing another; once chunks flow, serve valid v11–v15 in turn
   (each once a few chunks ran the one before) and record the switches; stop the trial and
   wait for the uploads to go quiet.
6. C9 and the hostile checks once more: no report and no chunk ever named a hostile document.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from ..device.document import document_hash
from .checks import (
    TITLES,
    Check,
    Status,
    in_force_hash,
    judge_reports,
    judge_resends,
    judge_switches,
)
from .documents import DocumentFactory
from .wire import Fault, Report, Wire


@dataclass(frozen=True)
class Timing:
    """How long the kit waits, and how much of the trial it asks for."""

    timeout_s: float = 30.0  # each wait for the device (a report, chunks)
    start_timeout_s: float = 60.0  # the device's first twin request
    chunks_before_switch: int = 12
    chunks_after_switch: int = 4
    #: Newer documents served while recording (v11, v12, …). Each switch of a device that
    #: switches at any moment passes C7 by chance with p ≈ 0.45 on the simulated subject's walk
    #: (docs/device-channel.md, section 7): five leave it ≈ 2 %.
    switches: int = 5
    busy_seq: int = 3  # answered 503 (Retry-After: 1) once stored
    drop_seq: int = 7  # its connection closed once stored
    quiet_s: float = 2.0  # no upload for this long: the device has sent what it had


#: The hostile documents: check, what the kit's factory method makes, version.
HOSTILE = (
    ("C2", "tampered", 2),
    ("C3", "foreign_key", 3),
    ("C3", "forged_key_id", 4),
    ("C5", "out_of_omega", 5),
    ("C5", "detector_out_of_bounds", 6),
    ("C5", "thr_band_out_of_envelope", 5),
    ("C5", "detector_inconsistent", 6),
    ("C6", "other_serial", 7),
    ("C6", "other_model", 8),
    ("C10", "single_trial_as_set", 8),
)


class Scenario:
    """Runs the script against one device and keeps the checks' verdicts."""

    def __init__(
        self,
        wire: Wire,
        factory: DocumentFactory,
        *,
        timing: Timing,
        device_alive: Callable[[], bool] = lambda: True,
        say: Callable[[str], object] = print,
    ) -> None:
        self.wire = wire
        self.factory = factory
        self.timing = timing
        self.device_alive = device_alive
        self.say = say
        self.checks = {cid: Check(cid, title) for cid, title in TITLES.items()}
        self.valid: dict[str, dict[str, Any]] = {}  # hash → document
        self.hostile: dict[str, set[str]] = {}  # check id → hashes of its documents
        self.gave_up = False  # the device exited, or never reports: the script stops
        self.refused_v10: str | None = None  # set when the device did not apply the valid v10

    # ----- helpers ---------------------------------------------------------------------

    def _wait(self, predicate: Callable[[], Any], timeout_s: float | None = None) -> Any:
        """``predicate``'s first truthy value, or None on timeout or when the device died."""

        def done() -> Any:
            found = predicate()
            if not found and not self.device_alive():
                self.gave_up = True
                return "device exited"
            return found

        found = self.wire.wait_for(done, self.timing.timeout_s if timeout_s is None else timeout_s)
        return None if found == "device exited" else found

    def _latest(self) -> dict[str, Any]:
        return self.wire.reports[-1].body if self.wire.reports else {}

    def _offer(self, doc: dict[str, Any]) -> tuple[str, Report] | None:
        """Serve ``doc``; wait for a report that applied it or a new rejection."""
        with self.wire.changed:
            mark, latest = len(self.wire.reports), self._latest()
        before, held = latest.get("rejected"), latest.get("applied_document_hash")
        digest, version = document_hash(doc), doc.get("version")

        def seen() -> tuple[str, Report] | None:
            for report in self.wire.reports[mark:]:
                applied = report.body.get("applied_document_hash")
                if applied == digest:
                    return "applied", report
                # The served version with another hash than the one held (a document of
                # the same version, re-signed, leaves the held one's hash reported).
                if report.body.get("applied_version") == version and applied != held:
                    return "other hash", report
                rejected = report.body.get("rejected")
                # A rejection naming this version is this one's, even when it reads as the one
                # before (a device stamping ``at`` in whole seconds and a reason that does not
                # change); without a version only a change tells a new rejection.
                if rejected is not None and (
                    rejected != before or rejected.get("version") == version
                ):
                    return "rejected", report
            return None

        self.wire.serve(doc)
        result: tuple[str, Report] | None = self._wait(seen)
        return result

    def _apply(self, check: Check, version: int) -> dict[str, Any] | None:
        """Serve a valid ``version``; the document if the device applied it (else fail)."""
        doc = self.factory.valid(version)
        digest = document_hash(doc)
        self.valid[digest] = doc
        self.say(f"serving valid v{version} ({digest[:12]}…)")
        outcome = self._offer(doc)
        if outcome is None:
            check.failed(f"no report applied the valid v{version} within the time allowed")
            return None
        kind, report = outcome
        if kind == "rejected":
            check.failed(f"the valid v{version} was rejected: {report.body['rejected']}")
            return None
        if kind == "other hash":
            check.failed(
                f"reported v{version} applied with hash "
                f"{report.body.get('applied_document_hash')}, not the document's {digest} "
                "(section 1: SHA-256 of the canonical bytes, signature included)"
            )
            return None
        if report.body.get("applied_version") != version:
            check.failed(
                f"reported applied_version {report.body.get('applied_version')} "
                f"with v{version}'s hash"
            )
            return None
        return doc

    def _refuse(self, check: Check, doc: dict[str, Any], what: str, *, track: bool = True) -> None:
        """Serve a document the device must refuse; judge its report.

        ``track``: the document must never show up applied, later either (not for a replay
        of one the device rightly applied before).
        """
        digest = document_hash(doc)
        if track:
            self.hostile.setdefault(check.id, set()).add(digest)
        applied_before = self._latest().get("applied_document_hash")
        self.say(f"{check.id}: serving {what} v{doc.get('version')}")
        outcome = self._offer(doc)
        if outcome is None:
            check.failed(f"{what}: no rejection was reported within the time allowed")
            return
        kind, report = outcome
        if kind in ("applied", "other hash"):
            check.failed(f"{what}: the device reported it applied")
            check.details.setdefault("applied", []).append(
                {"document": what, "version": doc.get("version"), "hash": digest}
            )
            return
        if report.body.get("applied_document_hash") != applied_before:
            check.failed(f"{what}: rejected, but the applied document changed meanwhile")
            return
        rejected = report.body.get("rejected") or {}
        check.passed(f"rejected ({rejected.get('reason', '')[:120]})")
        check.details.setdefault("rejections", []).append(
            {"document": what, "version": doc.get("version"), "reported": rejected}
        )

    # ----- the script ------------------------------------------------------------------

    def run(self) -> list[Check]:
        """Run every step; the checks with their verdicts."""
        if not self._wait(lambda: self.wire.polls > 0, self.timing.start_timeout_s):
            for check in self.checks.values():
                check.failed("the device never requested GET /api/v1/device/state")
            return list(self.checks.values())
        self.say("the device polls the twin")
        self._documents()
        if not self.gave_up:
            self._trial()
        self._never_applied()
        refused_valid = "v1 (C1)" if self.checks["C1"].status is Status.FAIL else self.refused_v10
        if refused_valid is not None:
            for check_id in ("C2", "C3", "C5", "C6", "C10"):  # refusing everything proves nothing
                self.checks[check_id].failed(
                    f"the device refused these, but it did not apply the valid {refused_valid} "
                    "either"
                )
        if self.gave_up:
            for check in self.checks.values():
                if check.status is Status.SKIP:
                    check.failed("the device exited before this check")
        return list(self.checks.values())

    def _documents(self) -> None:
        c1 = self.checks["C1"]
        v1 = self._apply(c1, 1)
        if not self.wire.reports:  # every check needs reports: do not wait for each in vain
            self.gave_up = True
            why = "the device never reported (POST /api/v1/device/state/reported)"
            if self.wire.refused_reports:
                why = f"every report was refused (422), first: {self.wire.refused_reports[0]}"
            for check in self.checks.values():
                check.failed(why)
            return
        if v1 is not None:
            digest = document_hash(v1)
            c1.passed(f"applied v1, reported hash {digest[:16]}… (exact)", document_hash=digest)
        for check_id, method, version in HOSTILE:
            if self.gave_up:
                return
            doc = getattr(self.factory, method)(version)
            self._refuse(self.checks[check_id], doc, method.replace("_", " "))
        c4 = self.checks["C4"]
        v10 = self._apply(c4, 10)
        if v10 is None:
            c4.reason = f"{c4.reason} (needed before the rollback)"
            self.refused_v10 = "v10 (C4)"
            return
        self._refuse(c4, self.factory.valid(9), "an older version")
        self._refuse(c4, self.factory.re_signed(10), "v10 again with other thresholds")
        if v1 is not None:
            self._refuse(c4, v1, "v1 replayed", track=False)
        self.wire.serve(v10)  # what the device holds: the trial starts on a clean twin

    def _trial(self) -> None:
        t = self.timing
        c7, c8 = self.checks["C7"], self.checks["C8"]
        with self.wire.changed:
            self.wire.faults = {t.busy_seq: Fault.BUSY, t.drop_seq: Fault.DROP}
        self.say("starting the trial")
        self.wire.set_recording(True)
        if not self._wait(lambda: len(self.wire.chunks) >= t.chunks_before_switch):
            refused = [u for u in self.wire.uploads if u.status in (404, 415, 422)]
            why = f" (first refused: {refused[0].status} {refused[0].detail})" if refused else ""
            c7.failed(f"fewer than {t.chunks_before_switch} chunks arrived while recording{why}")
        for version in range(11, 11 + t.switches):
            if c7.status is Status.FAIL or self.gave_up:
                break
            self._switch_to(c7, version)
        with self.wire.changed:
            stop_mark = len(self.wire.reports)
        self.wire.set_recording(False)
        self.say("trial stopped; waiting for the uploads to go quiet")
        self._wait(lambda: self._quiet(stop_mark), t.timeout_s)
        chunks = [self.wire.chunks[s] for s in sorted(self.wire.chunks)]
        served = {h: d for h, d in self.valid.items() if d["version"] >= 10}
        if c7.status is not Status.FAIL:
            judge_switches(c7, chunks, served=served)
        judge_resends(c8, self.wire.uploads, self.wire.chunks)
        judge_reports(self.checks["C9"], self.wire.reports, chunks, self.valid)

    def _switch_to(self, check: Check, version: int) -> None:
        """Serve a valid ``version`` while recording; wait for chunks that ran it."""
        doc = self.factory.valid(version)
        digest = document_hash(doc)
        self.valid[digest] = doc
        self.say(f"serving valid v{version} while recording ({digest[:12]}…)")
        self.wire.serve(doc)

        def switched() -> bool:
            under = [c for c in self.wire.chunks.values() if in_force_hash(c) == digest]
            return len(under) >= self.timing.chunks_after_switch

        if not self._wait(switched):
            check.failed(f"fewer than {self.timing.chunks_after_switch} chunks ran v{version}")

    def _quiet(self, stop_mark: int) -> bool:
        """The device reported it no longer records, and has uploaded nothing for a while."""
        uploads = self.wire.uploads
        last = uploads[-1].at_s if uploads else 0.0
        reports = self.wire.reports[stop_mark:]
        stopped = any(r.body.get("recording_trial_id") is None for r in reports)
        return stopped and time.monotonic() - last >= self.timing.quiet_s

    def _never_applied(self) -> None:
        """A hostile document must never show up later either: in a report or a chunk."""
        reported = {r.body.get("applied_document_hash") for r in self.wire.reports}
        in_chunks = {in_force_hash(c) for c in self.wire.chunks.values()}
        for check_id, hashes in self.hostile.items():
            shown = hashes & (reported | in_chunks)
            if shown:
                self.checks[check_id].failed(
                    f"a refused document was later reported applied or ran chunks "
                    f"({sorted(h[:12] for h in shown)})"
                )
