"""The online FSM and the threshold documents it runs on (docs/device-channel.md, section 3).

A document offered to :class:`ThresholdApplier` is verified (section 1), ordered against
the newest one it holds, written as last-known-good, and kept *pending*; it is applied to
the online recognizer only at a safe moment (``OnlineRecognizer.safe_to_switch``: stance in
walk with θ below the THR band, or seated), never mid-step. Same band and detector settings:
the recognizer keeps its detectors and takes the new thresholds. Other settings: a new
recognizer starts at that moment in the current mode.

Ordering (section 1, rule 5, made precise for a device that changes subjects):

- same subject: a newer ``version`` is accepted; the same version with the same hash is a
  no-op; the same version re-issued (another ``issued_at``, e.g. for a new session, same
  thresholds) is accepted; an older version is rejected as a replay;
- another subject (``version`` counts per subject): accepted only if issued after the
  document it replaces (``issued_at``), else rejected as a replay.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from datetime import datetime
from enum import StrEnum
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from ..core.fsm import OnlineRecognizer
from ..core.types import Mode, ThresholdSet
from .document import Accepted, DocumentRejected, verify

#: With no sample for this long the FSM is not running: nothing can be mid-step.
IDLE_AFTER_S = 1.0


class OfferStatus(StrEnum):
    """What became of an offered document."""

    PENDING = "pending"  # accepted, stored as last-known-good, applied at the next safe moment
    NOOP = "noop"  # the document already held (same version, same hash)
    REJECTED = "rejected"


@dataclass(frozen=True, slots=True)
class Offer:
    """The answer to ``offer``: status, the document's version (if readable), and why."""

    status: OfferStatus
    version: int | None
    reason: str | None = None


@dataclass(frozen=True, slots=True)
class Applied:
    """A document put in force: what the device reports, and where in the sample stream.

    ``sample_index`` is the number of samples the FSM had consumed when it switched: the
    new thresholds judge every sample from that index on.
    """

    version: int
    document_hash: str
    threshold_set_id: int | None
    subject_code: str
    applied_at_local_s: float
    sample_index: int
    mode: Mode
    new_recognizer: bool


@dataclass(frozen=True, slots=True)
class Rejection:
    """A refused document: its version (if readable), the reason, and when (device time)."""

    version: int | None
    reason: str
    at_local_s: float


def _issued_at(document: Mapping[str, Any]) -> datetime | None:
    try:
        return datetime.fromisoformat(str(document["issued_at"]))
    except (KeyError, ValueError):
        return None


def _readable_version(document: Any) -> int | None:
    version = document.get("version") if isinstance(document, Mapping) else None
    return version if isinstance(version, int) and not isinstance(version, bool) else None


class ThresholdApplier:
    """Holds the online recognizer; verifies, orders and applies threshold documents.

    ``step`` is called by the sample thread; ``offer`` and ``apply_if_idle`` may be called
    from others (a lock guards the swap).
    """

    def __init__(
        self,
        *,
        device_serial: str,
        exo_model: str,
        public_key: Ed25519PublicKey | None,
        sample_rate_hz: float,
        grf_reference: float | None,
        initial: Accepted | None = None,
        save_lkg: Callable[[dict[str, Any]], None] | None = None,
        local_clock: Callable[[], float] = time.time,
        monotonic: Callable[[], float] = time.monotonic,
        idle_after_s: float = IDLE_AFTER_S,
    ) -> None:
        self.device_serial = device_serial
        self.exo_model = exo_model
        self.public_key = public_key
        self.sample_rate_hz = sample_rate_hz
        self.grf_reference = grf_reference
        self._save_lkg = save_lkg
        self._local_clock = local_clock
        self._monotonic = monotonic
        self.idle_after_s = idle_after_s
        self._lock = threading.Lock()
        # One offer at a time, from ordering to pending: the long-poll, MQTT and the
        # first-start key path may offer at once, and an older document must not win.
        self._offer_lock = threading.Lock()
        self._applied: Accepted | None = None
        self._pending: Accepted | None = None
        self._history: list[Applied] = []
        self.last_rejection: Rejection | None = None
        self._samples = 0
        self._last_sample_at: float | None = None
        self._recognizer = OnlineRecognizer(
            self._effective(ThresholdSet.default(exo_model)), sample_rate_hz
        )
        if initial is not None:
            self._pending = initial
            self._apply_pending_locked()

    # ----- what is in force -------------------------------------------------------------

    @property
    def recognizer(self) -> OnlineRecognizer:
        """The online recognizer now in use."""
        return self._recognizer

    @property
    def thresholds(self) -> ThresholdSet:
        """The thresholds in force (Table I defaults until a document is applied)."""
        return self._recognizer.thresholds

    @property
    def applied(self) -> Accepted | None:
        """The document in force, or None while the Table I defaults are."""
        return self._applied

    @property
    def pending(self) -> Accepted | None:
        """An accepted document waiting for a safe moment."""
        return self._pending

    @property
    def history(self) -> list[Applied]:
        """Every document put in force, oldest first."""
        with self._lock:
            return list(self._history)

    @property
    def samples_seen(self) -> int:
        """Samples consumed by the FSM."""
        return self._samples

    def _effective(self, thresholds: ThresholdSet) -> ThresholdSet:
        """The set with the device's GRF calibration where the document leaves it open."""
        if thresholds.detector.grf_reference is not None:
            return thresholds
        if self.grf_reference is None:
            raise ValueError(
                "online detection needs a GRF reference: the document sets none and "
                "the device has no calibration (--grf-reference)"
            )
        detector = replace(thresholds.detector, grf_reference=self.grf_reference)
        return replace(thresholds, detector=detector)

    # ----- offering ---------------------------------------------------------------------

    def offer(self, document: Any) -> Offer:
        """Verify and order a document; keep it pending (and as last-known-good) if accepted."""
        version = _readable_version(document)
        try:
            if self.public_key is None:
                raise DocumentRejected("no server key is pinned yet to verify the document")
            accepted = verify(
                document,
                public_key=self.public_key,
                device_serial=self.device_serial,
                exo_model=self.exo_model,
            )
            self._effective(accepted.thresholds)  # a document the FSM cannot run is refused
        except (DocumentRejected, ValueError) as exc:
            return self.record_rejection(version, str(exc))
        with self._offer_lock:
            return self._order_and_keep(accepted)

    def _order_and_keep(self, accepted: Accepted) -> Offer:
        with self._lock:
            newest = self._pending or self._applied
            if newest is not None and accepted.hash == newest.hash:
                return Offer(OfferStatus.NOOP, accepted.version)
            problem = None if newest is None else _order_problem(accepted, newest)
        if problem is not None:
            return self.record_rejection(accepted.version, problem)
        if self._save_lkg is not None:
            try:
                self._save_lkg(accepted.document)
            except OSError as exc:
                return self.record_rejection(
                    accepted.version, f"cannot store last-known-good: {exc}"
                )
        with self._lock:
            self._pending = accepted
            applied = self._applied
            if applied is not None and accepted.thresholds == applied.thresholds:
                self._apply_pending_locked()  # a re-issue: nothing changes for the FSM
        return Offer(OfferStatus.PENDING, accepted.version)

    def record_rejection(self, version: int | None, reason: str) -> Offer:
        """Note a refused document (it is reported); return the rejection as an Offer."""
        self.last_rejection = Rejection(version, reason, self._local_clock())
        return Offer(OfferStatus.REJECTED, version, reason)

    # ----- the sample stream ------------------------------------------------------------

    def step(
        self,
        time_s: float,
        thigh_angle_deg: float,
        grf: float,
        thigh_velocity_deg_s: float | None = None,
    ) -> Mode:
        """Run one sample through the FSM; apply a pending document if now is safe."""
        with self._lock:
            mode = self._recognizer.step(time_s, thigh_angle_deg, grf, thigh_velocity_deg_s)
            self._samples += 1
            self._last_sample_at = self._monotonic()
            if self._pending is not None and self._recognizer.safe_to_switch:
                self._apply_pending_locked()
        return mode

    def apply_if_idle(self) -> Applied | None:
        """Apply a pending document when no sample came for ``idle_after_s`` (FSM not running).

        Still only at a safe moment of the FSM: a sample thread that stalled mid-swing
        (a slow disk, a busy CPU) must not get new thresholds between two samples of a step.
        """
        with self._lock:
            if self._pending is None:
                return None
            last = self._last_sample_at
            if last is not None and self._monotonic() - last < self.idle_after_s:
                return None
            if not self._recognizer.safe_to_switch:
                return None
            return self._apply_pending_locked()

    def _apply_pending_locked(self) -> Applied:
        accepted = self._pending
        assert accepted is not None
        thresholds = self._effective(accepted.thresholds)
        current = self._recognizer
        rebuilt = (
            thresholds.thr_band_deg != current.thresholds.thr_band_deg
            or thresholds.detector != current.thresholds.detector
        )
        if rebuilt:
            self._recognizer = OnlineRecognizer(
                thresholds, self.sample_rate_hz, initial=current.mode
            )
        else:
            current.set_thresholds(thresholds)
        record = Applied(
            version=accepted.version,
            document_hash=accepted.hash,
            threshold_set_id=accepted.document.get("threshold_set_id"),
            subject_code=str(accepted.document.get("subject_code", "")),
            applied_at_local_s=self._local_clock(),
            sample_index=self._samples,
            mode=current.mode,
            new_recognizer=rebuilt,
        )
        self._applied, self._pending = accepted, None
        self._history.append(record)
        return record


def _order_problem(new: Accepted, held: Accepted) -> str | None:
    """Why ``new`` must not replace ``held`` (section 1 rule 5, per subject), or None."""
    new_subject = new.document.get("subject_code")
    if new_subject != held.document.get("subject_code"):
        new_at, held_at = _issued_at(new.document), _issued_at(held.document)
        if new_at is None or held_at is None or new_at <= held_at:
            return (
                f"a document for subject {new_subject!r} issued at "
                f"{new.document.get('issued_at')!r}, not after the held one for "
                f"{held.document.get('subject_code')!r} ({held.document.get('issued_at')!r}): "
                "a replay"
            )
        return None
    if new.version < held.version:
        return f"version {new.version} is older than version {held.version} already held: a replay"
    if new.version == held.version and new.thresholds != held.thresholds:
        return (
            f"version {new.version} is already held with other thresholds; "
            "a changed set needs a new version"
        )
    if new.version == held.version:
        new_at, held_at = _issued_at(new.document), _issued_at(held.document)
        if new_at is None or held_at is None or new_at < held_at:
            return f"version {new.version} re-issued earlier than the held copy: a replay"
    return None
