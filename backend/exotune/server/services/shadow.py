"""Live shadow evaluation: each stored chunk replayed through the run's candidate, off the request.

When ingestion stores a new chunk (api/ingest.py ``receive_chunk``, after the live publish)
it hands it to :meth:`ShadowService.submit`, which never blocks: the chunk goes to a bounded
queue served by one worker thread per process. The worker replays the trial's chunks in seq
order through the candidate of its session's active personalization run
(``personalization_runs.candidate_set_id``) with :class:`exotune.core.shadow.ShadowReplay`
(the core detectors and FSM over a carried window: the modes of the offline replay) and
publishes a ``shadow`` message per chunk through the live hub (docs/api.md).

- **Most trials have no candidate**, and cost ingestion two dictionary look-ups per chunk:
  the worker keeps the sessions that have an active run (one query every ``REFRESH_S / 2``
  for the whole process, refreshed while it idles) and each trial's session (one query per
  trial, ever). A trial in such a session has its run looked up every ``REFRESH_S``. A
  changed candidate (a new step) starts the trial's replay afresh, rebuilt from its stored
  chunks, and sends ``scoreboard``.
- **Out of order**: a chunk whose predecessors are not all replayed waits; when they are
  stored (another process took them, this queue was full, or ingestion's thread has not
  handed them over yet) they are read back and replayed first; a read-back chunk's message
  goes out when its own hand-over comes (or at once, for one the full queue dropped). A
  chunk still missing after ``HOLD_S`` or ``HOLD_MAX`` waiting chunks is skipped, as the
  stored trial would join across the gap; if it arrives later, the replay is rebuilt from
  the stored chunks and its message sent.
- **A restart** loses nothing but time: a trial the worker does not know is rebuilt from
  its stored chunks (``ShadowReplay.rebuild``), then goes on with the new chunk.
- **Full queue**: the chunk is not queued (ingestion does not wait); the next chunk of its
  trial finds it missing, reads it back and replays it, so its message still goes out.

A process publishes only the chunks it received (with several processes behind a Redis
relay each device's chunks reach the page once, from the process that stored them).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy import bindparam, select
from sqlalchemy.orm import Session, sessionmaker

from ...core.shadow import ShadowReplay
from ...core.types import MODES, ThresholdSet
from ..db.models import (
    PersonalizationRunRow,
    PersonalizationStepRow,
    SampleChunkRow,
    ThresholdSetRow,
    TrialRow,
)
from ..push.live import LiveHub
from . import live
from .chunks import ChunkData, decode_chunk

log = logging.getLogger(__name__)

QUEUE_SIZE = 4096
REFRESH_S = 2.0
HOLD_S = 5.0
HOLD_MAX = 64
FORGET_S = 600.0
BATCH_MAX = 1024
_IDLE_S = 0.5

Samples = dict[str, np.ndarray]


@dataclass(frozen=True)
class Candidate:
    """What a trial's chunks are replayed with: the run's candidate set."""

    run_id: int
    set_id: int
    step: int | None
    thresholds: ThresholdSet
    sample_rate_hz: float


@dataclass
class _Cached:
    candidate: Candidate | None
    until: float


@dataclass
class _Chunk:
    seq: int
    t0_s: float
    sample_rate_hz: float
    samples: Samples
    mine: bool  # received by this process (its message is this process's to send)
    at: float = field(default_factory=time.monotonic)

    @property
    def n_samples(self) -> int:
        return len(self.samples["time_s"])


@dataclass
class _TrialShadow:
    candidate: Candidate
    replay: ShadowReplay
    next_seq: int
    held: dict[int, _Chunk] = field(default_factory=dict)
    undecided: list[_Chunk] = field(default_factory=list)  # fed, waiting for calibration
    skipped: set[int] = field(default_factory=set)
    # Read back from the database before their own hand-over came (a race with ingestion's
    # thread, or another process's chunk): their messages, in case that hand-over comes.
    unsent: dict[int, dict[str, Any]] = field(default_factory=dict)
    seen_at: float = field(default_factory=time.monotonic)


def chunk_samples(data: ChunkData) -> Samples:
    """A chunk's samples as float64, with the times ``decode_chunk`` gives the stored chunk."""
    n = data.n_samples
    time_s = data.t0_s + np.arange(n, dtype=np.float64) / data.sample_rate_hz
    offset = data.columns.get("time_offset_s")
    out: Samples = {"time_s": time_s if offset is None else time_s + offset.astype(np.float64)}
    for name in ("thigh_angle_deg", "grf", "thigh_velocity_deg_s"):
        if name in data.columns:
            out[name] = np.asarray(data.columns[name], dtype=np.float64)
    return out


def _stored(row: SampleChunkRow) -> _Chunk:
    decoded = decode_chunk(row)
    samples = {k: np.asarray(v, dtype=np.float64) for k, v in decoded.items() if k != "fsm_mode"}
    return _Chunk(row.seq, row.t0_s, row.sample_rate_hz, samples, mine=False)


def _joined(chunks: list[_Chunk]) -> Samples:
    names = ("time_s", "thigh_angle_deg", "grf")
    out = {name: np.concatenate([c.samples[name] for c in chunks]) for name in names}
    if any("thigh_velocity_deg_s" in c.samples for c in chunks):  # NaN where a chunk has none
        out["thigh_velocity_deg_s"] = np.concatenate(
            [c.samples.get("thigh_velocity_deg_s", np.full(c.n_samples, np.nan)) for c in chunks]
        )
    return out


def shadow_message(
    trial_id: int, chunk: _Chunk, candidate: Candidate, codes: np.ndarray
) -> dict[str, Any]:
    """The ``shadow`` message of one chunk (docs/api.md)."""
    return live.shadow(
        trial_id=trial_id,
        seq=chunk.seq,
        t0_s=chunk.t0_s,
        sample_rate_hz=chunk.sample_rate_hz,
        set_id=candidate.set_id,
        step=candidate.step,
        fsm_mode=[MODES[int(c)].value for c in codes.tolist()],
    )


class ShadowService:
    """The queue, the worker thread and each trial's replay, for one process."""

    def __init__(
        self,
        sessions: sessionmaker[Session],
        *,
        queue_size: int = QUEUE_SIZE,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._sessions = sessions
        self._hub: LiveHub | None = None  # the hub of the newest chunk (the app's)
        self._clock = clock
        self._queue: queue.Queue[tuple[int, _Chunk, LiveHub] | None] = queue.Queue(
            maxsize=queue_size
        )
        self._cache: dict[int, _Cached] = {}
        # The sessions with an active run, and until when that answer is used (the worker's).
        self._active: frozenset[int] = frozenset()
        self._active_until = float("-inf")
        self._session_of: dict[int, int] = {}  # trial → its session (never changes)
        self._trials: dict[int, _TrialShadow] = {}
        self._lost: dict[int, set[int]] = {}  # trial → seqs dropped from a full queue
        self._lost_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._start_lock = threading.Lock()
        self.dropped = 0

    # ----- ingestion's side (any thread, never blocks) -----------------------------------

    def submit(self, trial_id: int, seq: int, data: ChunkData, hub: LiveHub) -> None:
        """Queue a newly stored chunk for its trial's candidate (messages go to ``hub``)."""
        now = self._clock()
        cached = self._cache.get(trial_id)
        if cached is not None and cached.candidate is None and cached.until > now:
            return  # known: no candidate for this trial now
        session_id = self._session_of.get(trial_id)
        if session_id is not None and self._active_until > now and session_id not in self._active:
            return  # its session has no active run
        self._ensure_worker()
        chunk = _Chunk(seq, data.t0_s, data.sample_rate_hz, chunk_samples(data), mine=True)
        try:
            self._queue.put_nowait((trial_id, chunk, hub))
        except queue.Full:
            self.dropped += 1
            with self._lost_lock:
                self._lost.setdefault(trial_id, set()).add(seq)

    def stop(self) -> None:
        """Stop the worker (the app's shutdown); queued chunks are dropped."""
        thread = self._thread
        if thread is None:
            return
        while True:
            try:
                self._queue.get_nowait()
            except queue.Empty:
                break
        self._queue.put(None)
        thread.join(timeout=5.0)
        self._thread = None

    def idle(self) -> bool:
        """True when no chunk waits in the queue (tests and benchmarks wait for it)."""
        return self._queue.unfinished_tasks == 0

    def _ensure_worker(self) -> None:
        if self._thread is not None:
            return
        with self._start_lock:
            if self._thread is None:
                self._thread = threading.Thread(
                    target=self._work, name="exotune-shadow", daemon=True
                )
                self._thread.start()

    # ----- the worker ---------------------------------------------------------------------

    def _work(self) -> None:
        while True:
            self._refresh_active()
            try:
                batch = [self._queue.get(timeout=_IDLE_S)]
            except queue.Empty:
                self._expire_holds()
                continue
            while len(batch) < BATCH_MAX:  # what queued meanwhile goes in the same pass
                try:
                    batch.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            try:
                if not self._handle_batch(batch):
                    return
            finally:
                for _ in batch:
                    self._queue.task_done()
            self._expire_holds()

    def _handle_batch(self, batch: list[tuple[int, _Chunk, LiveHub] | None]) -> bool:
        """Replay a batch trial by trial (one window per trial); False at the stop sentinel."""
        by_trial: dict[int, list[_Chunk]] = {}
        for item in batch:
            if item is None:
                return False
            trial_id, chunk, self._hub = item
            by_trial.setdefault(trial_id, []).append(chunk)
        for trial_id, arrived in by_trial.items():
            try:
                self._handle(trial_id, arrived)
            except Exception:  # one trial's failure must not end the worker
                log.exception("shadow replay of trial %s failed", trial_id)
        return True

    def _publish(self, trial_id: int, message: dict[str, Any]) -> None:
        if self._hub is not None:
            self._hub.publish(trial_id, message)

    def _handle(self, trial_id: int, arrived: list[_Chunk]) -> None:
        """Hold the trial's new chunks, then replay all that are next in seq at once."""
        candidate = self._candidate(trial_id)
        if candidate is None:
            self._trials.pop(trial_id, None)
            return
        state = self._trials.get(trial_id)
        if state is not None and state.candidate != candidate:
            state = None  # a new step's candidate: start afresh
        if state is None:
            first = min(c.seq for c in arrived)
            state = self._rebuild(trial_id, candidate, before_seq=first)
            self._trials[trial_id] = state
        state.seen_at = time.monotonic()
        for chunk in arrived:
            if chunk.seq >= state.next_seq:
                state.held[chunk.seq] = chunk
            elif chunk.seq in state.unsent:
                self._publish(trial_id, state.unsent.pop(chunk.seq))
            elif chunk.seq in state.skipped:
                self._late(trial_id, state, chunk)
        self._drain(trial_id, state)

    def _refresh_active(self) -> None:
        """Read again which sessions have an active run, once half of ``REFRESH_S`` passed."""
        now = self._clock()
        if self._active_until - now > REFRESH_S / 2:
            return
        try:
            with self._sessions() as session:
                active = frozenset(session.scalars(_ACTIVE_SESSIONS))
        except Exception:  # the database is away: every chunk goes to the queue meanwhile
            log.warning("shadow replay: the active runs could not be read", exc_info=True)
            self._active_until = float("-inf")
            return
        self._active, self._active_until = active, now + REFRESH_S

    def _candidate(self, trial_id: int) -> Candidate | None:
        """The trial's candidate, from the cache or (every ``REFRESH_S``) the database."""
        now = self._clock()
        cached = self._cache.get(trial_id)
        if cached is not None and cached.until > now:
            return cached.candidate
        self._refresh_active()
        with self._sessions() as session:
            session_id = self._session_of.get(trial_id)
            if session_id is None:
                session_id = session.scalar(_SESSION_OF, {"trial_id": trial_id})
                if session_id is not None:
                    if len(self._session_of) > 4 * QUEUE_SIZE:
                        self._session_of.clear()
                    self._session_of[trial_id] = session_id
            if session_id is None or (
                self._active_until > now and session_id not in self._active
            ):  # not cached per trial: the active sessions say when its session has a run
                self._cache.pop(trial_id, None)
                return None
            found = lookup_candidate(session, trial_id=trial_id)
        if cached is not None and cached.candidate != found and found is not None:
            self._publish(trial_id, live.scoreboard(found.run_id))
        self._cache[trial_id] = _Cached(found, now + REFRESH_S)
        if len(self._cache) > 4 * QUEUE_SIZE:  # forget trials long gone
            self._cache = {k: v for k, v in self._cache.items() if v.until > now}
        return found

    def _rebuild(self, trial_id: int, candidate: Candidate, *, before_seq: int) -> _TrialShadow:
        """The trial's replay after its stored chunks before ``before_seq`` (a restart, a step)."""
        stored = self._load(trial_id, lambda c: c.seq < before_seq)
        state = _TrialShadow(
            candidate, ShadowReplay(candidate.thresholds, candidate.sample_rate_hz), 0
        )
        if stored:
            state.replay = ShadowReplay.rebuild(
                candidate.thresholds, candidate.sample_rate_hz, _joined(stored)
            )
            state.next_seq = stored[-1].seq + 1
            state.skipped = {s for s in range(state.next_seq) if s not in {c.seq for c in stored}}
            if state.replay.n_decided == 0:  # not calibrated yet: these wait with the rest
                state.undecided = stored
        return state

    def _load(self, trial_id: int, keep: Callable[[SampleChunkRow], bool]) -> list[_Chunk]:
        with self._sessions() as session:
            rows = session.scalars(
                select(SampleChunkRow)
                .where(SampleChunkRow.trial_id == trial_id)
                .order_by(SampleChunkRow.seq)
            )
            return [_stored(row) for row in rows if keep(row)]

    def _drain(self, trial_id: int, state: _TrialShadow) -> None:
        """Replay the held chunks that are next in seq; read back missing ones once stored.

        Consecutive chunks are fed in one piece: the replay's modes do not depend on how
        the samples are cut, and one window per trial and pass keeps a backlog cheap.
        """
        while state.held:
            if state.next_seq not in state.held and not self._read_back(trial_id, state):
                return
            run = []
            while state.next_seq in state.held:
                run.append(state.held.pop(state.next_seq))
                state.next_seq += 1
            self._feed(trial_id, state, run)

    def _read_back(self, trial_id: int, state: _TrialShadow) -> bool:
        """Hold the stored chunks between ``next_seq`` and the first held one; True if any."""
        first_held = min(state.held)
        with self._lost_lock:
            lost = self._lost.pop(trial_id, set())
        found = self._load(trial_id, lambda c: state.next_seq <= c.seq < first_held)
        for chunk in found:
            chunk.mine = chunk.seq in lost
            state.held[chunk.seq] = chunk
        return state.next_seq in state.held

    def _feed(self, trial_id: int, state: _TrialShadow, run: list[_Chunk]) -> None:
        codes = state.replay.feed(**_feed_args(run[0].samples if len(run) == 1 else _joined(run)))
        state.undecided.extend(run)
        self._publish_decided(trial_id, state, codes)

    def _publish_decided(self, trial_id: int, state: _TrialShadow, codes: np.ndarray) -> None:
        """Send the messages of the chunks whose modes ``codes`` (in order) decided."""
        offset = 0
        while state.undecided and offset + state.undecided[0].n_samples <= len(codes):
            chunk = state.undecided.pop(0)
            part = codes[offset : offset + chunk.n_samples]
            offset += chunk.n_samples
            message = shadow_message(trial_id, chunk, state.candidate, part)
            if chunk.mine:
                self._publish(trial_id, message)
            else:
                state.unsent[chunk.seq] = message
                while len(state.unsent) > HOLD_MAX:
                    del state.unsent[next(iter(state.unsent))]

    def _late(self, trial_id: int, state: _TrialShadow, chunk: _Chunk) -> None:
        """A skipped chunk arrived: rebuild from the stored trial and send its message."""
        stored = self._load(trial_id, lambda c: c.seq < state.next_seq)
        candidate = state.candidate
        state.replay = ShadowReplay.rebuild(
            candidate.thresholds, candidate.sample_rate_hz, _joined(stored)
        )
        state.skipped = {s for s in range(state.next_seq) if s not in {c.seq for c in stored}}
        state.undecided = [] if state.replay.n_decided else stored
        prefix = [c for c in stored if c.seq <= chunk.seq]  # the stored trial up to it
        replay = ShadowReplay(candidate.thresholds, candidate.sample_rate_hz)
        codes = replay.feed(**_feed_args(_joined(prefix)))
        if len(codes) == sum(c.n_samples for c in prefix):  # calibrated by then
            part = codes[len(codes) - chunk.n_samples :]
            self._publish(trial_id, shadow_message(trial_id, chunk, candidate, part))

    def _expire_holds(self) -> None:
        """Skip the gap of a trial whose held chunks waited too long (the gap stays a gap)."""
        now = time.monotonic()
        for trial_id, state in list(self._trials.items()):
            if now - state.seen_at > FORGET_S:  # the trial ended: a later chunk rebuilds it
                del self._trials[trial_id]
                continue
            if not state.held:
                continue
            oldest = min(c.at for c in state.held.values())
            if now - oldest < HOLD_S and len(state.held) <= HOLD_MAX:
                continue
            try:
                self._drain(trial_id, state)  # one more look in the database
                while state.held:
                    first = min(state.held)
                    state.skipped.update(range(state.next_seq, first))
                    state.next_seq = first
                    self._drain(trial_id, state)
            except Exception:
                log.exception("shadow replay of held chunks failed")


def _feed_args(samples: Samples) -> dict[str, Any]:
    return {
        "time_s": samples["time_s"],
        "thigh_angle_deg": samples["thigh_angle_deg"],
        "grf": samples["grf"],
        "thigh_velocity_deg_s": samples.get("thigh_velocity_deg_s"),
    }


_ACTIVE_SESSIONS = select(PersonalizationRunRow.session_id).where(
    PersonalizationRunRow.status == "active"
)
_SESSION_OF = select(TrialRow.session_id).where(TrialRow.id == bindparam("trial_id"))


def lookup_candidate(session: Session, *, trial_id: int) -> Candidate | None:
    """The candidate of the active run of the trial's session, or None (one query)."""
    row = session.execute(
        select(PersonalizationRunRow, ThresholdSetRow, TrialRow.sample_rate_hz)
        .join(TrialRow, TrialRow.session_id == PersonalizationRunRow.session_id)
        .join(ThresholdSetRow, ThresholdSetRow.id == PersonalizationRunRow.candidate_set_id)
        .where(TrialRow.id == trial_id, PersonalizationRunRow.status == "active")
    ).first()
    if row is None:
        return None
    run, set_row, rate = row
    if rate is None:  # no chunk yet: the trial's rate comes with its first
        return None
    step = session.scalar(
        select(PersonalizationStepRow.number).where(
            PersonalizationStepRow.run_id == run.id,
            PersonalizationStepRow.threshold_set_id == set_row.id,
        )
    )
    try:
        thresholds = ThresholdSet.from_dict(set_row.document)
    except ValueError:
        log.warning("run %s: candidate set %s cannot be replayed", run.id, set_row.id)
        return None
    return Candidate(run.id, set_row.id, step, thresholds, float(rate))
