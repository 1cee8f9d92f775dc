"""The online FSM and the threshold documents it runs on (docs/device-channel.md, section 3).

A document offered to :class:`ThresholdApplier` is verified (section 1), ordered against
the newest one it holds, written as last-known-good, and kept *pending*; it is applied to
the online recognizer only at a safe moment (``OnlineRecognizer.safe_to_switch``: stance in
walk with θ below the THR band, or seated), never mid-step. Same band and detector settings:
the recognizer keeps its detectors and takes the new thresholds. Other settings: a new
recognizer starts at that moment in the current mode.

Ordering (section 1, rule 5, made precise for a device that changes subjects). The same
subject is the same ``subject_id`` (codes are renamed and reused), or for documents of an
older server without one, the same ``subject_code``:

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
from typing import Any, ClassVar

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from ..core.fsm import OnlineRecognizer
from ..core.types import Mode, ThresholdSet
from .document import (
    SUBJECT_ID,
    Accepted,
    DocumentRejected,
    SingleTrial,
    verify,
    verify_single_trial,
)

#: With no sample for this long the FSM is not running: nothing can be mid-step.
IDLE_AFTER_S = 1.0
#: An exploration that must end reverts at the next safe moment, or after this long at the
#: latest (a subject who stands still in a swing-like posture must not keep the candidate).
REVERT_MAX_WAIT_S = 1.0
#: A single-trial document is taken only this soon after its trial's start (its ``issued_at``,
#: server time): "at the trial's start", not half-way through it after a lost link came back.
EXPLORATION_START_WINDOW_S = 10.0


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


class ExplorationStatus(StrEnum):
    """Where a single-trial document is in its life on the device."""

    PENDING = "pending"  # accepted for the trial, applied at the next safe moment
    IN_FORCE = "in_force"
    REVERTING = "reverting"  # must end: the approved set returns at the next safe moment
    ENDED = "ended"


@dataclass
class Exploration:
    """The single-trial document the device holds (never stored on disk), and its life."""

    single: SingleTrial
    accepted_at_mono_s: float
    status: ExplorationStatus = ExplorationStatus.PENDING
    applied_at_local_s: float | None = None
    revert_asked_mono_s: float | None = None
    ended_at_local_s: float | None = None
    end_reason: str | None = None

    @property
    def trial_id(self) -> int:
        """The trial the document is for."""
        return self.single.trial_id


@dataclass(frozen=True, slots=True)
class InForce:
    """Which set judged a sample: reported per chunk (``thresholds_in_force``)."""

    threshold_set_id: int | None
    document_hash: str | None
    single_trial: bool

    def as_json(self) -> dict[str, Any]:
        """The chunk's ``thresholds_in_force``."""
        return {
            "threshold_set_id": self.threshold_set_id,
            "document_hash": self.document_hash,
            "single_trial": self.single_trial,
        }


DEFAULTS_IN_FORCE = InForce(None, None, False)  # the Table I defaults, no document


class WithoutForceSensor:
    """What stands for the online recognizer on a device with no GRF calibration.

    A device with no force sensor (``exotune device run --source none``) follows the twin,
    verifies, applies and reports documents, but no sample ever reaches an FSM; the heel-strike
    detector's fractions refer to a loaded level it does not have, so it keeps the thresholds
    in force and refuses a sample instead of judging it.
    """

    #: No sample ever arrives: nothing is under way, a document may switch at any moment.
    safe_to_switch: ClassVar[bool] = True

    def __init__(self, thresholds: ThresholdSet, *, initial: Mode = Mode.WALK) -> None:
        self.thresholds = thresholds
        self.mode = initial

    def set_thresholds(self, thresholds: ThresholdSet) -> None:
        """Hold new thresholds (there are no detectors to keep)."""
        self.thresholds = thresholds

    def step(self, *_sample: float | None) -> Mode:
        """Refuse the sample: without a GRF calibration no heel strike can be detected."""
        raise ValueError(
            "a sample reached a device without a GRF calibration: the heel-strike detector "
            "needs the force sensor's loaded level (the sample source's grf_reference, or "
            "--grf-reference)"
        )


class ThresholdApplier:
    """Holds the online recognizer; verifies, orders and applies threshold documents.

    ``step`` is called by the sample thread; ``offer`` and ``apply_if_idle`` may be called
    from others (a lock guards the swap). ``grf_reference`` None is a device with no force
    sensor: it takes no samples (:class:`WithoutForceSensor`).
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
        server_now: Callable[[], float | None] | None = None,
        revert_max_wait_s: float = REVERT_MAX_WAIT_S,
        exploration_start_window_s: float = EXPLORATION_START_WINDOW_S,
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
        self._server_now = server_now or (lambda: None)
        self.revert_max_wait_s = revert_max_wait_s
        self.exploration_start_window_s = exploration_start_window_s
        self._exploration: Exploration | None = None
        self._ended_trials: set[int] = set()
        self._in_force = DEFAULTS_IN_FORCE
        self.judged_by = DEFAULTS_IN_FORCE  # the set that judged the last sample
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
        self._recognizer = self._recognizer_for(
            self._effective(ThresholdSet.default(exo_model)), Mode.WALK
        )
        if initial is not None:
            self._pending = initial
            self._apply_pending_locked()

    # ----- what is in force -------------------------------------------------------------

    @property
    def recognizer(self) -> OnlineRecognizer | WithoutForceSensor:
        """The online recognizer now in use (its stand-in on a device without calibration)."""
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
        if thresholds.detector.grf_reference is not None or self.grf_reference is None:
            return thresholds
        detector = replace(thresholds.detector, grf_reference=self.grf_reference)
        return replace(thresholds, detector=detector)

    def _recognizer_for(
        self, thresholds: ThresholdSet, initial: Mode
    ) -> OnlineRecognizer | WithoutForceSensor:
        """A recognizer for the effective set, or its stand-in when it has no GRF reference."""
        if thresholds.detector.grf_reference is None:
            return WithoutForceSensor(thresholds, initial=initial)
        return OnlineRecognizer(thresholds, self.sample_rate_hz, initial=initial)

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
            exploring = self._exploring_locked()
            if applied is not None and accepted.thresholds == applied.thresholds and not exploring:
                self._apply_pending_locked()  # a re-issue: nothing changes for the FSM
        return Offer(OfferStatus.PENDING, accepted.version)

    def record_rejection(self, version: int | None, reason: str) -> Offer:
        """Note a refused document (it is reported); return the rejection as an Offer."""
        self.last_rejection = Rejection(version, reason, self._local_clock())
        return Offer(OfferStatus.REJECTED, version, reason)

    # ----- single-trial (exploration) documents ----------------------------------------

    @property
    def exploration(self) -> Exploration | None:
        """The single-trial document held now or last (None: never one in this process)."""
        return self._exploration

    @property
    def in_force(self) -> InForce:
        """Which set the FSM runs now."""
        return self._in_force

    def _exploring_locked(self) -> bool:
        found = self._exploration
        return found is not None and found.status is not ExplorationStatus.ENDED

    def offer_exploration(
        self, document: Any, *, recording_trial_id: int | None, seen_start: bool
    ) -> Offer:
        """Verify a single-trial document and hold it for the trial it names (never on disk).

        Refused: a document that does not verify or whose scope is not for the trial this
        device records now; a trial whose start this process did not see (``seen_start``
        False: after a restart, the approved set runs); a trial whose exploration has ended;
        a document past ``not_after`` or with the server clock unknown; another subject's.
        """
        version = _readable_version(document)
        try:
            if self.public_key is None:
                raise DocumentRejected("no server key is pinned yet to verify the document")
            single = verify_single_trial(
                document,
                public_key=self.public_key,
                device_serial=self.device_serial,
                exo_model=self.exo_model,
            )
        except (DocumentRejected, ValueError) as exc:
            return self.record_rejection(version, f"single-trial document: {exc}")
        with self._offer_lock, self._lock:
            held = self._exploration
            if held is not None and held.trial_id != recording_trial_id:
                # its trial no longer records: it ends (reverts at a safe moment) before
                # another trial's document is judged
                self._end_exploration_locked(f"trial {held.trial_id} is no longer recording")
            problem = self._exploration_problem(single, recording_trial_id, seen_start)
            if problem == "":
                return Offer(OfferStatus.NOOP, version)
            if problem is None:
                self._exploration = Exploration(single, self._monotonic())
                return Offer(OfferStatus.PENDING, version)
        return self.record_rejection(version, f"single-trial document: {problem}")

    def _exploration_problem(
        self, single: SingleTrial, recording_trial_id: int | None, seen_start: bool
    ) -> str | None:
        """Why a verified single-trial document must not run now ("" for the one held)."""
        held = self._exploration
        if held is not None and held.single.accepted.hash == single.accepted.hash:
            return (
                ""
                if held.status is not ExplorationStatus.ENDED
                else (f"the exploration of trial {single.trial_id} has ended ({held.end_reason})")
            )
        if single.trial_id != recording_trial_id:
            return (
                f"it is for trial {single.trial_id}, and this device records {recording_trial_id}"
            )
        if single.trial_id in self._ended_trials:
            return f"the exploration of trial {single.trial_id} has ended already"
        if not seen_start:
            return (
                f"this device did not see trial {single.trial_id} start (it restarted since): "
                "a single-trial document applies only from its trial's start"
            )
        if held is not None and held.status is not ExplorationStatus.ENDED:
            return f"another single-trial document is held for trial {held.trial_id}"
        now = self._server_now()
        if now is None:
            return "the server clock is not known, so not_after cannot be checked"
        if now >= single.not_after_s:
            return "its not_after has passed"
        started = _issued_at(single.accepted.document)
        if started is None or now - started.timestamp() > self.exploration_start_window_s:
            return (
                f"its trial started more than {self.exploration_start_window_s:g} s ago: a "
                "single-trial document applies only at its trial's start"
            )
        base = self._pending or self._applied
        if base is None:
            return "no approved document of the subject is held to compare the subject with"
        same = _same_subject(single.accepted, base)
        if same is not True:
            return same if isinstance(same, str) else "it is for another subject"
        return None

    def end_exploration(self, reason: str) -> None:
        """End the held exploration: revert to the approved set at the next safe moment."""
        with self._lock:
            self._end_exploration_locked(reason)

    def _end_exploration_locked(self, reason: str) -> None:
        found = self._exploration
        if found is None or found.status in (ExplorationStatus.ENDED, ExplorationStatus.REVERTING):
            return
        self._ended_trials.add(found.trial_id)
        found.end_reason = reason
        if found.status is ExplorationStatus.PENDING:  # never applied: nothing to revert
            found.status = ExplorationStatus.ENDED
            found.ended_at_local_s = self._local_clock()
            return
        found.status = ExplorationStatus.REVERTING
        found.revert_asked_mono_s = self._monotonic()
        if self._last_sample_at is None or (
            self._monotonic() - self._last_sample_at >= self.idle_after_s
        ):
            self._revert_locked(found)  # the FSM is not running: at once

    def _check_limits_locked(self) -> None:
        """End an exploration whose ``not_after`` or ``max_duration_s`` has passed."""
        found = self._exploration
        if found is None or found.status not in (
            ExplorationStatus.PENDING,
            ExplorationStatus.IN_FORCE,
        ):
            return
        if self._monotonic() - found.accepted_at_mono_s >= found.single.max_duration_s:
            self._end_exploration_locked(
                f"max_duration_s ({found.single.max_duration_s:g} s) passed"
            )
            return
        now = self._server_now()
        if now is None:
            self._end_exploration_locked("the server clock is no longer known")
        elif now >= found.single.not_after_s:
            self._end_exploration_locked("not_after passed")

    def check_exploration(self) -> None:
        """Apply the time limits now (the housekeeping thread calls it between samples)."""
        with self._lock:
            self._check_limits_locked()

    def _start_exploration_locked(self, found: Exploration) -> None:
        self._switch_locked(found.single.accepted.thresholds)
        found.status = ExplorationStatus.IN_FORCE
        found.applied_at_local_s = self._local_clock()
        self._in_force = _in_force_of(found.single.accepted, single_trial=True)

    def _revert_locked(self, found: Exploration) -> None:
        """Back to the approved set (a newer one, if it came meanwhile), or the defaults."""
        found.status = ExplorationStatus.ENDED
        found.ended_at_local_s = self._local_clock()
        if self._pending is not None:
            self._apply_pending_locked()
            return
        applied = self._applied
        if applied is None:
            self._switch_locked(ThresholdSet.default(self.exo_model))
            self._in_force = DEFAULTS_IN_FORCE
        else:
            self._switch_locked(applied.thresholds)
            self._in_force = _in_force_of(applied, single_trial=False)

    # ----- the sample stream ------------------------------------------------------------

    def step(
        self,
        time_s: float,
        thigh_angle_deg: float,
        grf: float,
        thigh_velocity_deg_s: float | None = None,
    ) -> Mode:
        """Run one sample through the FSM; switch documents if now is safe."""
        with self._lock:
            self._check_limits_locked()
            self.judged_by = self._in_force
            mode = self._recognizer.step(time_s, thigh_angle_deg, grf, thigh_velocity_deg_s)
            self._samples += 1
            self._last_sample_at = self._monotonic()
            self._switch_if_due_locked(safe=self._recognizer.safe_to_switch)
        return mode

    def _switch_if_due_locked(self, *, safe: bool) -> None:
        """After a sample (or idle): revert, start an exploration, or apply a pending document.

        While a single-trial document is in force a new approved document waits: it is what
        the device reverts to.
        """
        found = self._exploration
        status = None if found is None else found.status
        if found is not None and status is ExplorationStatus.REVERTING:
            asked = found.revert_asked_mono_s or 0.0
            if safe or self._monotonic() - asked >= self.revert_max_wait_s:
                self._revert_locked(found)
            return
        if found is not None and status is ExplorationStatus.PENDING:
            if safe:
                self._start_exploration_locked(found)
            return
        if status is ExplorationStatus.IN_FORCE:
            return
        if self._pending is not None and safe:
            self._apply_pending_locked()

    def apply_if_idle(self) -> Applied | None:
        """Apply a pending document when no sample came for ``idle_after_s`` (FSM not running).

        Still only at a safe moment of the FSM: a sample thread that stalled mid-swing
        (a slow disk, a busy CPU) must not get new thresholds between two samples of a step.
        """
        with self._lock:
            self._check_limits_locked()
            last = self._last_sample_at
            idle = last is None or self._monotonic() - last >= self.idle_after_s
            if self._exploration is not None and idle:
                before = len(self._history)
                self._switch_if_due_locked(safe=self._recognizer.safe_to_switch)
                return self._history[-1] if len(self._history) > before else None
            if self._pending is None or not idle:
                return None
            if not self._recognizer.safe_to_switch:
                return None
            return self._apply_pending_locked()

    def _switch_locked(self, thresholds: ThresholdSet) -> bool:
        """Put a set in force in the running FSM; True when a new recognizer had to start."""
        thresholds = self._effective(thresholds)
        current = self._recognizer
        rebuilt = (
            thresholds.thr_band_deg != current.thresholds.thr_band_deg
            or thresholds.detector != current.thresholds.detector
        )
        if rebuilt:
            self._recognizer = self._recognizer_for(thresholds, current.mode)
        else:
            current.set_thresholds(thresholds)
        return rebuilt

    def _apply_pending_locked(self) -> Applied:
        accepted = self._pending
        assert accepted is not None
        current = self._recognizer
        rebuilt = self._switch_locked(accepted.thresholds)
        self._in_force = _in_force_of(accepted, single_trial=False)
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


def _in_force_of(accepted: Accepted, *, single_trial: bool) -> InForce:
    return InForce(accepted.document.get("threshold_set_id"), accepted.hash, single_trial)


def _same_subject(new: Accepted, held: Accepted) -> bool | str:
    """Whether two documents are of one subject, or why ``new`` is refused outright.

    By ``subject_id`` when both carry it (a code can be renamed, and then reused by another
    subject: review finding H1); by ``subject_code`` when neither does (documents of an older
    server). A document without the id after one with it is refused: it can only be an older
    server's document replayed. One with the id after one without is another subject's.
    """
    new_id, held_id = new.document.get(SUBJECT_ID), held.document.get(SUBJECT_ID)
    if held_id is not None and new_id is None:
        return (
            "a document without subject_id after one with it (subject "
            f"{held.document.get('subject_code')!r}): an older server's document, a replay"
        )
    if held_id is None and new_id is not None:
        return False
    if new_id is not None:
        return bool(new_id == held_id)
    return bool(new.document.get("subject_code") == held.document.get("subject_code"))


def _order_problem(new: Accepted, held: Accepted) -> str | None:
    """Why ``new`` must not replace ``held`` (section 1 rule 5, per subject), or None."""
    new_subject = new.document.get("subject_code")
    same = _same_subject(new, held)
    if isinstance(same, str):
        return same
    if not same:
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
