"""Sends the spool over one WebSocket (``/api/v1/device/stream``), falling back to PUT.

The chunks go out oldest first as frames (device/frames.py), up to ``WINDOW`` of them
before their acks; an ack carries the status the PUT of that chunk would have had, and
the spool is updated exactly as uploader.py's table says (a chunk leaves the spool only
on its 201 or 200 ack; 4xx refusals are dead letters; ``retry_after_s`` is honoured).
After an ack that asks to wait or retry, the frames in flight are answered first, then
the stream starts again from the oldest chunk left (a re-sent chunk that was stored is a
200). An ack that does not come within ``ack_timeout_s``, or a socket that drops, is a
failure: the socket is opened again and the unacknowledged chunks are re-sent.

Fallback to ``PUT …/chunks/{seq}`` (the wrapped :class:`Uploader`) for ``FALLBACK_S``:
when the server refuses the upgrade (404 from a server without the stream, a proxy that
does not pass WebSockets), or when ``FAILURES_BEFORE_FALLBACK`` sockets in a row closed
before any ack. An unreachable server is not a reason (PUT would not fare better): the
stream is retried with the usual backoff. Close codes: 4401 (bad or rotated token) backs
off like a 401, 1013 waits a second.
"""

from __future__ import annotations

import json
import logging
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from .chunks import CONTENT_TYPE
from .frames import STREAM_PATH, encode_frame
from .spool import SpooledChunk
from .uploader import Attempt, Outcome, Uploader

log = logging.getLogger(__name__)
WINDOW = 16  # frames in flight (the server reads 64 ahead)
FALLBACK_S = 300.0
FAILURES_BEFORE_FALLBACK = 3
CLOSE_UNAUTHENTICATED = 4401
CLOSE_TRY_LATER = 1013
MAX_FRAME_BYTES = 16 * 1024 * 1024  # what the client takes (acks are small)


def stream_url(server_url: str) -> str:
    """The stream's ``ws://`` / ``wss://`` URL under the server's base URL."""
    base = server_url.rstrip("/")
    if base.startswith("https://"):
        return "wss://" + base.removeprefix("https://") + STREAM_PATH
    return "ws://" + base.removeprefix("http://") + STREAM_PATH


def frame_of(chunk: SpooledChunk) -> bytes | str:
    """The frame of a spooled chunk: binary for EXO1, text for a JSON body."""
    if chunk.content_type == CONTENT_TYPE:
        return encode_frame(chunk.trial_id, chunk.seq, chunk.body, chunk.in_force)
    body = json.loads(chunk.body)
    return json.dumps(body | {"trial_id": chunk.trial_id, "seq": chunk.seq})


class StreamRefused(Exception):
    """The server (or a proxy) answered the upgrade with an HTTP status: no stream there."""


class _Lost(Exception):
    """The socket failed (closed, timed out): reconnect and re-send what is unacknowledged."""

    def __init__(self, detail: str, *, code: int | None = None) -> None:
        super().__init__(detail)
        self.code = code


class StreamUploader:
    """Drains a spool over the chunk stream, or by PUT through ``put`` when it must."""

    def __init__(
        self,
        put: Uploader,
        *,
        server_url: str,
        token: str,
        ack_timeout_s: float = 10.0,
        on_event: Callable[[str], object] | None = None,
    ) -> None:
        self.put = put
        self.spool = put.spool
        self.stats = put.stats
        self.url = stream_url(server_url)
        self.token = token
        self.ack_timeout_s = ack_timeout_s
        self._on_event = on_event
        self._put_until = 0.0  # monotonic time until which chunks go by PUT
        self._closed_early = 0  # sockets in a row that closed before any ack
        self.streaming = False
        self.fallbacks = 0  # times it fell back to PUT
        self.connections = 0  # sockets opened

    def stop(self) -> None:
        """Ask ``run`` to return (after the frame in flight)."""
        self.put.stop()

    def _event(self, message: str) -> None:
        log.info("%s", message)
        if self._on_event is not None:
            self._on_event(message)

    def run(self, *, idle_wait_s: float = 0.2) -> None:
        """Send until ``stop()``: over the stream, or by PUT while falling back."""
        while not self.put.stopped:
            try:
                if time.monotonic() < self._put_until:
                    if self.put.run_once() is None:
                        self.spool.wait_for_chunk(idle_wait_s)
                elif self.spool.wait_for_chunk(idle_wait_s) is not None:
                    self._stream_once(idle_wait_s)
            except Exception as exc:  # a spool error must not end the uploads
                self.stats.last_error = f"uploader error: {type(exc).__name__}: {exc}"
                log.exception("streaming failed; retrying")
                self.put.wait(1.0)

    def _fall_back(self, why: str) -> None:
        self.streaming = False
        self.fallbacks += 1
        self._put_until = time.monotonic() + FALLBACK_S
        self._closed_early = 0
        self._event(f"{why}: uploading chunks by PUT for {FALLBACK_S:.0f} s")

    def _stream_once(self, idle_wait_s: float) -> None:
        """One socket: open it, send and take acks until it fails or the uploader stops."""
        oldest = self.spool.oldest()
        try:
            ws = connect(
                self.url,
                additional_headers={"Authorization": f"Bearer {self.token}"},
                open_timeout=self.ack_timeout_s,
                close_timeout=2.0,
                compression=None,  # float32 samples barely compress; the CPU is the device's
                max_size=MAX_FRAME_BYTES,
            )
        except InvalidStatus as exc:
            self._fall_back(f"the server refused the chunk stream ({exc.response.status_code})")
            return
        except InvalidHandshake as exc:
            self._fall_back(f"the chunk stream could not be opened ({exc})")
            return
        except (OSError, TimeoutError) as exc:  # unreachable: PUT would not do better
            self._back_off(oldest, None, f"{type(exc).__name__}: {exc}")
            return
        self.connections += 1
        if not self.streaming:
            self.streaming = True
            self._event(f"streaming chunks over {self.url}")
        acked_before = self.stats.acknowledged
        try:
            with ws:
                self._pump(ws, idle_wait_s)
        except _Lost as lost:
            self._lost(lost, oldest, early=self.stats.acknowledged == acked_before)

    def _lost(self, lost: _Lost, oldest: SpooledChunk | None, *, early: bool) -> None:
        if lost.code == CLOSE_UNAUTHENTICATED:
            self._back_off(oldest, 401, str(lost))
            return
        if lost.code == CLOSE_TRY_LATER:
            self.put.wait(1.0)
            return
        self._closed_early = self._closed_early + 1 if early else 0
        if self._closed_early >= FAILURES_BEFORE_FALLBACK:
            self._fall_back(f"the chunk stream keeps failing ({lost})")
            return
        self._back_off(oldest, None, str(lost))

    def _back_off(self, chunk: SpooledChunk | None, status: int | None, detail: str) -> None:
        if chunk is None:
            self.stats.last_error = detail
            self.put.wait(1.0)
            return
        attempt = self.put.failed(chunk, status, detail)
        self.spool.record_failure(chunk.id, f"{status or 'no answer'}: {detail}")
        self.put.count(attempt)
        self.put.wait(attempt.wait_s)

    def _pump(self, ws: ClientConnection, idle_wait_s: float) -> None:
        """Keep ``WINDOW`` frames in flight and judge their acks, until stopped."""
        inflight: deque[SpooledChunk] = deque()
        last_id = 0
        while not self.put.stopped:
            if len(inflight) < WINDOW:
                for chunk in self.spool.after(last_id, WINDOW - len(inflight)):
                    _send(ws, frame_of(chunk))
                    inflight.append(chunk)
                    last_id = chunk.id
            if not inflight:
                self.spool.wait_for_chunk(idle_wait_s)
                continue
            attempt = self._take_ack(ws, inflight)
            if attempt.outcome in (Outcome.RETRY_AFTER, Outcome.BACKOFF):
                while inflight:  # the rest are answered (and judged) first
                    self._take_ack(ws, inflight)
                self.put.wait(attempt.wait_s)
                last_id = 0  # then again from the oldest chunk left

    def _take_ack(self, ws: ClientConnection, inflight: deque[SpooledChunk]) -> Attempt:
        ack = _receive(ws, self.ack_timeout_s)
        key = (ack.get("trial_id"), ack.get("seq"))
        chunk = next((c for c in inflight if (c.trial_id, c.seq) == key), None)
        if chunk is None:
            raise _Lost(f"an ack for no chunk in flight: {str(ack)[:200]}")
        inflight.remove(chunk)
        status = int(ack.get("status", 0))
        attempt = self.put.judge(
            chunk,
            status,
            str(ack.get("detail", "")),
            from_server=True,
            retry_after=ack.get("retry_after_s", 1),
        )
        self.put.count(attempt)
        return attempt


def _send(ws: ClientConnection, frame: bytes | str) -> None:
    try:
        ws.send(frame)
    except ConnectionClosed as exc:
        raise _lost_from(exc) from None
    except OSError as exc:
        raise _Lost(f"{type(exc).__name__}: {exc}") from None


def _receive(ws: ClientConnection, timeout_s: float) -> dict[str, Any]:
    try:
        message = ws.recv(timeout=timeout_s)
    except TimeoutError:
        raise _Lost(f"no ack within {timeout_s:g} s") from None
    except ConnectionClosed as exc:
        raise _lost_from(exc) from None
    except OSError as exc:
        raise _Lost(f"{type(exc).__name__}: {exc}") from None
    try:
        ack = json.loads(message)
    except ValueError:
        raise _Lost("the server sent something that is not an ack") from None
    if not isinstance(ack, dict) or ack.get("type") != "ack":
        raise _Lost(f"the server sent something that is not an ack: {str(ack)[:200]}")
    return ack


def _lost_from(exc: ConnectionClosed) -> _Lost:
    received = exc.rcvd
    if received is None:
        return _Lost("the chunk stream was cut")
    reason = received.reason or "no reason given"
    return _Lost(
        f"the server closed the chunk stream ({received.code}: {reason})", code=received.code
    )
