"""The device client: the twin, the online FSM, the clock and the upload spool together.

:class:`DeviceClient` runs four background threads (twin long-poll, uploader,
housekeeping: clock, reports, idle application, trust-on-first-use key; and a watchdog of
the single-trial document's limits, which makes no request) plus paho's
network thread with ``--mqtt``; the caller's sample loop calls :meth:`DeviceClient.feed`
for every sample. Nothing here needs the server to be reachable: the FSM runs on the
last-known-good document (or the Table I defaults), chunks wait in the spool.
"""

from __future__ import annotations

import json
import random
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import httpx
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

from ..core.types import Mode
from .applier import OfferStatus, ThresholdApplier
from .chunks import CONTENT_TYPE, ChunkBuffer
from .clock import LocalClock, OffsetEstimate, ServerClock
from .document import key_id
from .reported_state import StateReporter
from .sources import Sample
from .spool import Spool
from .state import StateDir
from .streamer import StreamUploader
from .twin import TwinFollower, fetch_signing_key
from .uploader import Attempt, Outcome, Uploader, backoff_s

if TYPE_CHECKING:
    from .mqtt_uploader import MqttUploader

FIRMWARE = "exotune-device/0.1"
NOT_CONTACTED = "not contacted yet"


@dataclass(frozen=True)
class DeviceConfig:
    """What a device is told at provisioning (command-line options of ``exotune device``)."""

    server_url: str
    token: str
    serial: str
    exo_model: str
    state_dir: Path
    server_key: Ed25519PublicKey | None = None
    #: Without a provisioned or pinned key, pin the key the server presents first (weaker:
    #: whoever answers first, a proxy in the middle included, is trusted). Off by default.
    trust_on_first_use: bool = False
    mqtt_url: str | None = None
    #: How chunks reach the server: ``stream`` (one WebSocket, falling back to PUT; the
    #: default; device/streamer.py), ``put`` (or ``http``: one PUT per chunk;
    #: device/uploader.py) or ``mqtt`` (through the broker of ``mqtt_url``;
    #: device/mqtt_uploader.py).
    upload_transport: str = "stream"
    firmware: str = FIRMWARE
    chunk_s: float = 0.1
    long_poll_s: float = 30.0
    clock_refresh_s: float = 60.0
    report_every_s: float = 30.0
    http_timeout_s: float = 10.0
    #: While a single-trial (exploration) document is held: without a successful twin
    #: exchange for this long the link counts as lost and the approved set returns. The
    #: long-poll then waits at most a third of it, so a working link answers in time.
    exploration_link_timeout_s: float = 5.0


@dataclass(frozen=True)
class DeviceStatus:
    """A snapshot for status displays."""

    server_problem: str | None
    mqtt_problem: str | None
    applied_version: int | None
    applied_hash: str | None
    pending_version: int | None
    last_rejection: str | None
    desired_trial_id: int | None
    streaming_trial_id: int | None
    mode: Mode
    samples_fed: int
    spooled: int
    acknowledged: int
    dead_letters: int
    upload_problem: str | None
    clock_offset_s: float | None
    clock_rtt_s: float | None
    exploration: str | None = None


_UNSEEN: Any = object()  # no twin answer yet in this process


class DeviceClient:
    """One device: follow the twin, run the FSM on what it approved, stream the samples."""

    def __init__(
        self,
        config: DeviceConfig,
        *,
        sample_rate_hz: float,
        grf_reference: float | None,
        local_clock: LocalClock = time.time,
        rng: random.Random | None = None,
        on_event: Callable[[str], object] | None = None,
    ) -> None:
        self.config = config
        self.sample_rate_hz = sample_rate_hz
        self.local_clock = local_clock
        self.rng = rng or random.Random()
        self._on_event = on_event
        self.state = StateDir(config.state_dir)
        key = self._pinned_key()
        loaded = self.state.load_lkg(
            public_key=key, device_serial=config.serial, exo_model=config.exo_model
        )
        self._lkg_unverified = key is None and self.state.lkg_path.exists()
        self.applier = ThresholdApplier(
            device_serial=config.serial,
            exo_model=config.exo_model,
            public_key=key,
            sample_rate_hz=sample_rate_hz,
            grf_reference=grf_reference,
            initial=loaded.accepted,
            save_lkg=self.state.save_lkg,
            local_clock=local_clock,
            server_now=self._server_now,
        )
        if loaded.accepted is not None:
            self._event(f"running on last-known-good v{loaded.accepted.version}")
        else:
            self._event(f"running on the Table I defaults of {config.exo_model}")
        if loaded.problem is not None and loaded.quarantined_to is not None:
            self.applier.record_rejection(loaded.version, loaded.problem)
            self._event(f"{loaded.problem} (kept as {loaded.quarantined_to.name})")
        self.spool = Spool(self.state.spool_path)
        self._http = [self._new_http() for _ in range(3)]
        poll_http, upload_http, misc_http = self._http
        self.clock = ServerClock(
            misc_http, local_clock=local_clock, refresh_s=config.clock_refresh_s
        )
        self.uploader = self._uploader(upload_http)
        self.follower = TwinFollower(
            poll_http,
            on_desired=self.handle_desired,
            on_status=self._server_status,
            wait_s=config.long_poll_s,
            rng=self.rng,
        )
        self._mqtt: Any = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()
        self._desired_lock = threading.Lock()
        self._server_problem: str | None = NOT_CONTACTED
        self._mqtt_problem: str | None = None
        self._desired_trial: int | None = None
        self._streaming_trial: int | None = None
        self._buffer: ChunkBuffer | None = None
        self._samples_per_chunk = max(1, round(config.chunk_s * sample_rate_hz))
        self._last_mode = Mode.WALK
        self._samples_fed = 0
        self._discarded = 0
        self.reporter = StateReporter(
            misc_http,
            applier=self.applier,
            clock=self.clock,
            firmware=config.firmware,
            every_s=config.report_every_s,
            rng=self.rng,
            on_problem=self._event,
            dead_letters=self.spool.dead_letter_count,
        )
        self._next_key_try = 0.0
        self._key_failures = 0
        self._said_unprovisioned = False
        self._logged_applied = len(self.applier.history)
        self._remembered: OffsetEstimate | None = None
        self._last_document: Any = None
        self._key_lock = threading.Lock()
        self._observed_trial: Any = _UNSEEN
        self._seen_start: set[int] = set()
        self._last_contact = time.monotonic()
        self._logged_exploration: tuple[int, str] | None = None
        self._resume_from_state()

    # ----- set-up -----------------------------------------------------------------------

    def _new_http(self) -> httpx.Client:
        return httpx.Client(
            base_url=self.config.server_url,
            headers={"Authorization": f"Bearer {self.config.token}"},
            timeout=self.config.http_timeout_s,
        )

    def _uploader(self, http: httpx.Client) -> Uploader | StreamUploader | MqttUploader:
        """The spool's sender: the chunk stream (falling back to PUT over ``http``), PUT
        alone (``upload_transport="put"`` or ``"http"``), or MQTT (``"mqtt"``)."""
        if self.config.upload_transport == "mqtt" and self.config.mqtt_url:
            from .mqtt_uploader import MqttUploader  # paho only when MQTT is used (as .mqtt)

            return MqttUploader(
                self.config.mqtt_url,
                serial=self.config.serial,
                spool=self.spool,
                rng=self.rng,
                on_attempt=self._attempt,
            )
        put = Uploader(http, self.spool, rng=self.rng, on_attempt=self._attempt)
        if self.config.upload_transport != "stream":
            return put
        return StreamUploader(
            put,
            server_url=self.config.server_url,
            token=self.config.token,
            ack_timeout_s=self.config.http_timeout_s,
            on_event=self._event,
        )

    def _pinned_key(self) -> Ed25519PublicKey | None:
        pinned = self.state.pinned_key()
        given = self.config.server_key
        if given is None:
            return pinned
        if pinned is None or key_id(pinned) != key_id(given):
            self.state.pin_key(given)
            self._event(f"pinned the provisioned server key {key_id(given)}")
        return given

    def _resume_from_state(self) -> None:
        """Go on with the trial and clock offset of the last run (see state.py, twin.json)."""
        remembered = self.state.load_twin()
        trial_id = remembered.get("active_trial_id")
        clock = remembered.get("clock")
        try:
            if isinstance(clock, dict):
                estimate = OffsetEstimate(
                    float(clock["offset_s"]), float(clock["rtt_s"]), float(clock["at_local_s"]), 0
                )
                self.clock.seed(estimate)
                self._remembered = estimate
        except (KeyError, TypeError, ValueError):
            pass
        if isinstance(trial_id, int) and not isinstance(trial_id, bool):
            self._desired_trial = trial_id
            self._event(f"resuming trial {trial_id} (recording when this device last knew)")

    def _remember(self) -> None:
        """Write the recording trial and the clock estimate to the state directory."""
        estimate = self.clock.estimate_now
        clock = None
        if estimate is not None:
            clock = {
                "offset_s": estimate.offset_s,
                "rtt_s": estimate.rtt_s,
                "at_local_s": estimate.at_local_s,
            }
        try:
            self.state.save_twin({"active_trial_id": self._desired_trial, "clock": clock})
        except OSError as exc:
            self._event(f"cannot remember the twin in {self.state.twin_path}: {exc}")
        self._remembered = estimate

    def _server_now(self) -> float | None:
        """Server time now, or None before the clock offset is known."""
        return None if self.clock.offset_s is None else self.clock.now()

    def _event(self, message: str) -> None:
        if self._on_event is not None:
            self._on_event(message)

    def start(self) -> DeviceClient:
        """Start following the twin, uploading and housekeeping (returns at once)."""
        targets = {
            "twin": self.follower.run,
            "upload": self.uploader.run,
            "housekeeping": self._housekeeping,
            "watchdog": self._watchdog,
        }
        for name, target in targets.items():
            thread = threading.Thread(target=target, name=f"exotune-device-{name}", daemon=True)
            thread.start()
            self._threads.append(thread)
        if self.config.mqtt_url:
            from .mqtt import MqttDesired

            self._mqtt = MqttDesired(
                self.config.mqtt_url,
                serial=self.config.serial,
                on_desired=self.handle_desired,
                on_status=self._mqtt_status,
            )
            self._mqtt.start()
        return self

    def stop(self, *, flush: bool = True) -> None:
        """Stop the threads; with ``flush`` the partial chunk is spooled first (nothing lost).

        Chunks not yet acknowledged stay in the spool for the next start.
        """
        if flush:
            with self._lock:
                self._close_chunk()
        self._stop.set()
        self.follower.stop()
        self.uploader.stop()
        if self._mqtt is not None:
            self._mqtt.stop()
        follower, others = self._threads[:1], self._threads[1:]
        for thread in others:
            thread.join(timeout=self.config.http_timeout_s + 5)
        if self._threads:
            # a last report on the way out (errors are only noted)
            self.reporter.send(recording_trial_id=self._streaming_trial, timeout_s=3.0)
        for http in self._http:
            http.close()
        # Closing does not interrupt a long-poll blocked in a read: its (daemon) thread ends
        # when the server answers, at the latest after ``long_poll_s``.
        for thread in follower:
            thread.join(timeout=2)
        self.spool.close()

    def __enter__(self) -> DeviceClient:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ----- the twin ---------------------------------------------------------------------

    def handle_desired(self, desired: dict[str, Any], via: str) -> None:
        """Act on a desired state (from the long-poll or MQTT): thresholds and active trial.

        Only the signed threshold document is taken from MQTT: anyone who can publish on
        the broker could forge the rest, so the active trial comes from the authenticated
        long-poll alone.
        """
        with self._desired_lock:
            document = desired.get("threshold_set")
            if document is not None:
                self._last_document = document
                if self.applier.public_key is None:
                    self._tofu_key(at_once=True)
                self._offer(document, via)
            if via == "mqtt":
                return
            trial = desired.get("active_trial")
            trial_id = trial.get("id") if isinstance(trial, dict) else None
            if trial_id is not None and self.clock.offset_s is None:
                try:
                    self.clock.estimate()
                except (httpx.HTTPError, KeyError, TypeError, ValueError):
                    pass  # streaming starts once the clock is known (housekeeping)
            if not isinstance(trial_id, int) or isinstance(trial_id, bool):
                trial_id = None
            with self._lock:
                changed = trial_id != self._desired_trial
                if changed:
                    self._event(
                        f"trial {trial_id} is recording: streaming it"
                        if trial_id is not None
                        else f"trial {self._desired_trial} is no longer recording"
                    )
                self._desired_trial = trial_id
            if changed:
                self._remember()
            self._follow_exploration(desired.get("exploration"), trial_id)

    def _follow_exploration(self, document: Any, trial_id: int | None) -> None:
        """A single-trial document from the long-poll: offer it, or end the one held."""
        if self._observed_trial is not _UNSEEN and trial_id not in (None, self._observed_trial):
            self._seen_start.add(trial_id)  # this process saw the trial start
        self._observed_trial = trial_id
        held = self.applier.exploration
        # The held document ends when its trial no longer records, whatever else the answer
        # carries (the next trial's own document, one that does not verify): an answer in
        # which its trial stopped may have been missed.
        if held is not None and held.end_reason is None and trial_id != held.trial_id:
            self.applier.end_exploration(f"trial {held.trial_id} stopped")
        elif held is not None and held.end_reason is None and document is None:
            self.applier.end_exploration(
                "the server no longer serves it (revoked, or its time is up)"
            )
        if document is None:
            return
        offer = self.applier.offer_exploration(
            document, recording_trial_id=trial_id, seen_start=trial_id in self._seen_start
        )
        if offer.status is OfferStatus.PENDING:
            # Before the follower's next request: it must wait briefly enough to prove the link.
            self.follower.wait_s = self._exploration_wait_s()
            self._event(f"single-trial v{offer.version} accepted for trial {trial_id}")
        elif offer.status is OfferStatus.REJECTED:
            self._event(f"single-trial v{offer.version} rejected: {offer.reason}")
            self.reporter.due = True

    def _offer(self, document: Any, via: str) -> None:
        offer = self.applier.offer(document)
        if offer.status is OfferStatus.PENDING:
            self._event(f"v{offer.version} accepted via {via}; applying at a safe moment")
        elif offer.status is OfferStatus.REJECTED:
            self._event(f"v{offer.version} rejected ({via}): {offer.reason}")
            self.reporter.due = True

    def _server_status(self, problem: str | None) -> None:
        if problem is None:
            self._last_contact = time.monotonic()
        before = self._server_problem
        if problem is None and before is not None:
            self._event("server reachable")
        elif problem is not None and before in (None, NOT_CONTACTED):
            self._event(problem)
        self._server_problem = problem

    def _mqtt_status(self, problem: str | None) -> None:
        if problem != self._mqtt_problem:
            self._event("MQTT subscribed" if problem is None else problem)
        self._mqtt_problem = problem

    # ----- samples ----------------------------------------------------------------------

    def feed(self, sample: Sample) -> Mode:
        """Run one sample through the FSM and, while a trial records, into the spool."""
        self._enforce_link()  # on the sample thread too: no network call can hold it up
        mode = self.applier.step(
            sample.local_time_s, sample.thigh_angle_deg, sample.grf, sample.thigh_velocity_deg_s
        )
        in_force = self.applier.judged_by.as_json()
        with self._lock:
            self._samples_fed += 1
            self._last_mode = mode
            streaming = self._desired_trial if self.clock.offset_s is not None else None
            buffer = self._buffer
            if buffer is not None and buffer.trial_id != streaming:
                # The twin says that trial stopped recording: the server refuses its late
                # samples (409), so the unspooled rest is counted, not sent.
                self._discarded += len(buffer)
                self._buffer = None
            if streaming != self._streaming_trial:
                self._streaming_trial = streaming
                self.reporter.due = True
            if streaming is None:
                return mode
            if self._buffer is not None and self._buffer.in_force != in_force:
                self._close_chunk()  # one set per chunk: the switch starts a new one
            if self._buffer is None:
                self._buffer = ChunkBuffer(streaming, self.sample_rate_hz, in_force)
            self._buffer.add(
                self.clock.to_server(sample.local_time_s),
                sample.thigh_angle_deg,
                sample.grf,
                sample.thigh_velocity_deg_s,
                mode,
            )
            if len(self._buffer) >= self._samples_per_chunk:
                self._close_chunk()
        return mode

    def _close_chunk(self) -> None:
        """Spool the buffered samples (caller holds ``_lock``)."""
        buffer, self._buffer = self._buffer, None
        if buffer is None or not len(buffer):
            return
        in_force = None if buffer.in_force is None else json.dumps(buffer.in_force, sort_keys=True)
        self.spool.append(
            buffer.trial_id,
            buffer.encode(),
            content_type=CONTENT_TYPE,
            n_samples=len(buffer),
            in_force=in_force,
        )

    def flush(self, timeout_s: float) -> bool:
        """Spool the partial chunk and wait until the spool is empty (True) or time is up."""
        with self._lock:
            self._close_chunk()
        return self.spool.wait_until_empty(timeout_s)

    def _attempt(self, attempt: Attempt) -> None:
        if attempt.outcome is Outcome.DEAD:
            chunk = attempt.chunk
            self._event(
                f"chunk {chunk.seq} of trial {chunk.trial_id} refused ({attempt.status}): "
                f"{attempt.detail} — kept in the dead-letter table"
            )

    # ----- housekeeping -----------------------------------------------------------------

    def _housekeeping(self) -> None:
        while not self._stop.wait(0.1):
            self._tofu_key()
            self.applier.apply_if_idle()
            history = self.applier.history
            for record in history[self._logged_applied :]:
                how = "new detector settings" if record.new_recognizer else "same detectors"
                self._event(
                    f"v{record.version} applied at sample {record.sample_index} "
                    f"in {record.mode.value} ({how})"
                )
                self.reporter.due = True
            self._logged_applied = len(history)
            if self.clock.refresh_if_due() is not self._remembered:
                self._remember()
            self.reporter.maybe_send(recording_trial_id=self._streaming_trial)

    def _exploration_wait_s(self) -> float:
        """The long-poll's wait while a single-trial document is held: a third of the link limit."""
        return min(self.config.long_poll_s, self.config.exploration_link_timeout_s / 3)

    def _watchdog(self) -> None:
        """The single-trial document's limits, every 0.1 s, in a thread that makes no request.

        The housekeeping thread's requests (reports, the clock) can block for
        ``http_timeout_s`` on a dead link, longer than the link limit itself.
        """
        while not self._stop.wait(0.1):
            self._watch_exploration()
            if self.applier.exploration is not None:
                self.applier.apply_if_idle()  # a revert of an FSM that stopped meanwhile

    def _enforce_link(self) -> None:
        """End a held single-trial document when the twin has not answered for too long."""
        held = self.applier.exploration
        if held is None or held.end_reason is not None:
            return
        link_s = self.config.exploration_link_timeout_s
        silent_s = time.monotonic() - self._last_contact
        if silent_s > link_s:
            self.applier.end_exploration(
                f"link lost: no twin exchange for {silent_s:.1f} s (limit {link_s:g} s)"
            )

    def _watch_exploration(self) -> None:
        """Time limits and the link while a single-trial document is held; log its changes."""
        held = self.applier.exploration
        active = held is not None and held.end_reason is None
        self.follower.wait_s = self._exploration_wait_s() if active else self.config.long_poll_s
        if active:
            self.applier.check_exploration()
            self._enforce_link()
        held = self.applier.exploration
        if held is not None and (held.trial_id, held.status.value) != self._logged_exploration:
            self._logged_exploration = (held.trial_id, held.status.value)
            why = f" ({held.end_reason})" if held.end_reason else ""
            self._event(f"single-trial document of trial {held.trial_id}: {held.status.value}{why}")
            self.reporter.due = True

    def _tofu_key(self, *, at_once: bool = False) -> None:
        """Without a pinned key, fetch the server's once and pin it (trust on first use).

        Only with ``trust_on_first_use``: otherwise a device without a provisioned key applies
        nothing (every document is refused for want of a key) and says so once.
        """
        with self._key_lock:
            if self.applier.public_key is not None:
                return
            if not self.config.trust_on_first_use:
                if not self._said_unprovisioned:
                    self._said_unprovisioned = True
                    self._event(
                        "no server key is provisioned or pinned and trust on first use is off: "
                        "no thresholds are applied until the server's key is provisioned"
                    )
                return
            if not at_once and time.monotonic() < self._next_key_try:
                return
            try:
                with self._new_http() as http:
                    key = fetch_signing_key(http)
            except (httpx.HTTPError, KeyError, TypeError, ValueError) as exc:
                self._key_failures += 1
                self._next_key_try = time.monotonic() + backoff_s(self._key_failures, self.rng)
                if self._key_failures == 1:
                    self._event(f"no server key pinned and cannot fetch it yet ({exc})")
                return
            self.state.pin_key(key)
            self.applier.public_key = key
        self._event(f"pinned the server key {key_id(key)} on first use (trust on first use)")
        if self._lkg_unverified:
            self._lkg_unverified = False
            loaded = self.state.load_lkg(
                public_key=key, device_serial=self.config.serial, exo_model=self.config.exo_model
            )
            if loaded.accepted is not None:
                self.applier.offer(loaded.accepted.document)
            elif loaded.problem is not None:
                self.applier.record_rejection(loaded.version, loaded.problem)
                self._event(loaded.problem)
        if self._last_document is not None:  # refused before for want of a key
            self._offer(self._last_document, "the twin, now that the key is pinned")

    def report_body(self) -> dict[str, Any]:
        """The reported state as it would be sent now."""
        return self.reporter.body(recording_trial_id=self._streaming_trial)

    # ----- status -----------------------------------------------------------------------

    def status(self) -> DeviceStatus:
        """A snapshot of the client's state."""
        applied = self.applier.applied
        pending = self.applier.pending
        rejection = self.applier.last_rejection
        estimate = self.clock.estimate_now
        stats = self.uploader.stats
        with self._lock:
            return DeviceStatus(
                server_problem=self._server_problem,
                mqtt_problem=self._mqtt_problem,
                applied_version=None if applied is None else applied.version,
                applied_hash=None if applied is None else applied.hash,
                pending_version=None if pending is None else pending.version,
                last_rejection=None
                if rejection is None
                else f"v{rejection.version}: {rejection.reason}",
                desired_trial_id=self._desired_trial,
                streaming_trial_id=self._streaming_trial,
                mode=self._last_mode,
                samples_fed=self._samples_fed,
                spooled=self.spool.pending_count(),
                acknowledged=stats.acknowledged,
                dead_letters=self.spool.dead_letter_count(),
                upload_problem=stats.last_error,
                clock_offset_s=None if estimate is None else estimate.offset_s,
                clock_rtt_s=None if estimate is None else estimate.rtt_s,
                exploration=None
                if self.applier.exploration is None
                else f"trial {self.applier.exploration.trial_id}: "
                f"{self.applier.exploration.status.value}",
            )

    @property
    def discarded_samples(self) -> int:
        """Samples buffered when their trial stopped (the server would refuse them)."""
        return self._discarded
