"""``/device/stream``: a device's chunks over one WebSocket, each acknowledged after its commit.

The device's bearer token is checked once, when the socket opens (accepted, then closed
with 4401 and the reason when it is not a device token; 1013 when the database cannot
say). Then every message is one chunk (device/frames.py: a binary frame with the EXO1 body,
or a text frame with the PUT's JSON body plus ``trial_id`` and ``seq``) and the server
answers each with an ack naming its trial and seq, whose ``status`` is what the PUT of
that chunk would answer: 201, 200, 409, 403, 404, 413, 422, 429, 503, 507 (docs/device-channel.md).

The chunks are stored by the same code as a PUT's (api/ingest.py's parse and rate limit,
services/ingest.py's group-committing writer, chunk_store's rules). Frames are read ahead
(``READ_AHEAD`` of them): whatever has arrived is handled in one worker thread and written
with the other uploads of the process in one transaction (no thread waits for the commit:
``ChunkWriter.store_async``), and the acks go out in the frames' order once it is
committed. At most ``ingest_max_inflight`` sockets have a batch in hand at once
(``Ingestion.stream_slots``); the others wait for a slot (a PUT would be refused with 503),
reading no more frames meanwhile.

The token is checked again every ``RECHECK_S`` (before the next batch): after a rotation
the socket is closed with 4401 at the latest then, the batch in hand unanswered (the
device re-sends it, and a new socket with the old token is refused).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter, WebSocket
from starlette.concurrency import run_in_threadpool
from starlette.websockets import WebSocketDisconnect

from ...device.frames import FrameError, decode_frame
from ..db.base import INT_MAX
from ..deps import device_token_of
from ..errors import AppError, AuthenticationError, InvalidInputError
from ..middleware import BodyTooLargeError
from ..schemas.trials import ChunkOut, StreamChunkIn
from ..services import ingest
from ..services.chunk_store import Decision, DeviceChunk
from ..services.ingest import BAD_DEVICE_TOKEN
from .ingest import BINARY_TYPE, JSON_TYPE, Ingestion, announce, parse_chunk

router = APIRouter(prefix="/device", tags=["device ingestion"])

READ_AHEAD = 64  # frames read before their acks are sent (the device's window is smaller)
RECHECK_S = 5.0  # the token is checked again this often
CLOSE_UNAUTHENTICATED = 4401
CLOSE_INVALID_FRAME = 1007
CLOSE_TRY_LATER = 1013
CLOSE_SERVER_ERROR = 1011
MAX_REASON_BYTES = 123


@dataclass(frozen=True, slots=True)
class Frame:
    """One chunk as it arrived: named, not yet parsed (or refused before parsing)."""

    trial_id: int
    seq: int
    media_type: str
    body: bytes
    in_force: bytes | None = None
    refused: AppError | None = None


class FrameUnreadable(Exception):
    """A frame without a readable trial and seq: the socket is closed (1007)."""


def read_frame(message: Mapping[str, Any], *, max_bytes: int) -> Frame:
    """The frame of a WebSocket message; ``FrameUnreadable`` when it names no chunk."""
    data: bytes | None = message.get("bytes")
    if data is not None:
        try:
            trial_id, seq, in_force, body = decode_frame(data)
        except FrameError as exc:
            raise FrameUnreadable(str(exc)) from None
        frame = Frame(trial_id, seq, BINARY_TYPE, body, in_force)
        size = len(data)
    else:
        text = message.get("text") or ""
        named = _named(text)
        frame = Frame(*named, JSON_TYPE, text.encode("utf-8"))
        size = len(frame.body)
    if size > max_bytes:
        too_large = AppError(BodyTooLargeError(max_bytes).detail, status_code=413)
        return Frame(frame.trial_id, frame.seq, "", b"", refused=too_large)
    return frame


def _named(text: str) -> tuple[int, int]:
    """``trial_id`` and ``seq`` of a JSON frame (the rest is checked like a PUT's body)."""
    try:
        head = json.loads(text)
    except ValueError as exc:
        raise FrameUnreadable(f"A text frame is one JSON object ({exc}).") from None
    trial_id, seq = (
        (head.get("trial_id"), head.get("seq")) if isinstance(head, dict) else (None, None)
    )
    if (
        not isinstance(trial_id, int)
        or not isinstance(seq, int)
        or bool
        in (
            type(trial_id),
            type(seq),
        )
    ):
        raise FrameUnreadable("A text frame names its chunk with integer trial_id and seq.")
    return trial_id, seq


def ack(trial_id: int, seq: int, decision: Decision) -> dict[str, Any]:
    """The answer to one frame: the PUT's status and body (``detail``, ``retry_after_s``)."""
    head: dict[str, Any] = {"type": "ack", "trial_id": trial_id, "seq": seq}
    if isinstance(decision, AppError):
        head |= {"status": decision.status_code, "detail": decision.message}
        retry_after = (decision.headers or {}).get("Retry-After")
        if retry_after is not None:
            head["retry_after_s"] = int(retry_after)
        return head
    stored, created = decision
    body = ChunkOut.model_validate(stored).model_dump(mode="json")
    return body | head | {"status": 201 if created else 200}


class _Stream:
    """One device's open socket."""

    def __init__(self, websocket: WebSocket, ingestion: Ingestion, *, device_id: int) -> None:
        self.websocket = websocket
        self.ingestion = ingestion
        self.device_id = device_id
        state = websocket.app.state
        self.settings = state.settings
        self.live_hub = getattr(state, "live_hub", None)
        self.shadow = getattr(state, "shadow", None)
        self.metrics = state.metrics

    def prepare(self, frames: list[Frame]) -> tuple[list[Decision | None], list[DeviceChunk]]:
        """Limit and parse a batch of frames: refusals, and chunks to store."""
        decisions: list[Decision | None] = []
        wanted: list[DeviceChunk] = []
        for frame in frames:
            try:
                if frame.refused is not None:
                    raise frame.refused
                self.ingestion.rate.take(self.device_id)
                data = parse_chunk(
                    frame.media_type, frame.body, frame.in_force, model=StreamChunkIn
                )
                if frame.trial_id > INT_MAX or frame.seq > INT_MAX:
                    raise InvalidInputError(
                        f"trial_id and seq are at most {INT_MAX}, "
                        f"not {frame.trial_id} and {frame.seq}."
                    )
                encoded = ingest.encode(data, seq=frame.seq)
            except AppError as exc:
                decisions.append(exc)
                continue
            decisions.append(None)
            wanted.append(DeviceChunk(self.device_id, frame.trial_id, frame.seq, encoded))
        return decisions, wanted

    def finish(
        self,
        frames: list[Frame],
        decisions: list[Decision | None],
        stored: list[tuple[DeviceChunk, Decision]],
    ) -> tuple[list[str], int]:
        """Announce the new chunks and write the acks; and the new samples."""
        acks, samples, left = [], 0, iter(stored)
        for frame, decision in zip(frames, decisions, strict=True):
            if decision is None:
                request, decision = next(left)
                if not isinstance(decision, AppError) and decision[1]:
                    samples += decision[0].n_samples
                    announce(
                        request.trial_id,
                        request.seq,
                        request.encoded,
                        live_hub=self.live_hub,
                        shadow=self.shadow,
                    )
            acks.append(json.dumps(ack(frame.trial_id, frame.seq, decision), allow_nan=False))
        return acks, samples

    async def handle(self, frames: list[Frame]) -> tuple[list[str], int]:
        """Parse, store (committed) and answer a batch of frames, holding a stream slot.

        Parsing and answering run on the event loop (a batch of 16 frames costs ~1 ms of
        CPU): a worker thread per batch cost more in GIL hand-offs than it saved. Unlike a
        PUT, refused at once when every slot is taken, the stream waits for one: meanwhile
        it reads no more frames, and the device's window fills up.
        """
        async with self.ingestion.stream_slots:
            decisions, wanted = self.prepare(frames)
            stored = await self.ingestion.writer.store_async(wanted)
            return self.finish(frames, decisions, list(zip(wanted, stored, strict=True)))

    async def serve(self) -> None:
        """Read frames ahead, answer them batch by batch until the device disconnects."""
        frames: asyncio.Queue[Frame | None] = asyncio.Queue(READ_AHEAD)
        reader = asyncio.create_task(self._read(frames))
        try:
            await self._answer(frames)
        finally:
            reader.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await reader

    async def _read(self, frames: asyncio.Queue[Frame | None]) -> None:
        limit = self.settings.max_body_bytes
        try:
            while True:
                message = await self.websocket.receive()
                if message["type"] == "websocket.disconnect":
                    break
                try:
                    frame = read_frame(message, max_bytes=limit)
                except FrameUnreadable as exc:
                    await _close(self.websocket, CLOSE_INVALID_FRAME, str(exc))
                    break
                await frames.put(frame)
        finally:
            await frames.put(None)

    async def _answer(self, frames: asyncio.Queue[Frame | None]) -> None:
        loop = asyncio.get_running_loop()
        next_check = loop.time() + RECHECK_S
        while True:
            first = await frames.get()
            if first is None:
                return
            batch = [first]
            while not frames.empty() and len(batch) < READ_AHEAD:
                frame = frames.get_nowait()
                if frame is None:
                    frames.put_nowait(None)  # answer what came, then stop
                    break
                batch.append(frame)
            if loop.time() >= next_check:
                if not await self._still_valid():
                    return
                next_check = loop.time() + RECHECK_S
            try:
                acks, samples = await self.handle(batch)
            except Exception:  # not a refusal: an unexpected failure of the writer
                await _close(self.websocket, CLOSE_SERVER_ERROR, "The server failed; re-send.")
                raise
            if samples:
                self.metrics.chunk_stored(samples)
            try:
                for message in acks:
                    await self.websocket.send_text(message)
            except (WebSocketDisconnect, RuntimeError, OSError):  # the device went away
                return

    async def _still_valid(self) -> bool:
        """Check the token again; close the socket (4401) once it no longer is this device's."""
        try:
            token = device_token_of(self.websocket)
            device_id = await run_in_threadpool(self.ingestion.writer.authenticate, token)
        except AuthenticationError as exc:
            await _close(self.websocket, CLOSE_UNAUTHENTICATED, exc.message)
            return False
        except AppError:  # the database is busy: check again before the next batch
            return True
        if device_id != self.device_id:
            await _close(self.websocket, CLOSE_UNAUTHENTICATED, BAD_DEVICE_TOKEN)
            return False
        return True


async def _close(websocket: WebSocket, code: int, reason: str) -> None:
    """Close the socket with a reason cut to the protocol's 123 bytes (whole characters)."""
    cut = reason.encode("utf-8")[:MAX_REASON_BYTES].decode("utf-8", errors="ignore")
    with contextlib.suppress(Exception):  # already closed, or the transport is stuck
        async with asyncio.timeout(2.0):
            await websocket.close(code, cut)


@router.websocket("/stream")
async def device_stream(websocket: WebSocket) -> None:
    """Take a device's chunks as frames; answer each with an ack once it is committed."""
    ingestion = Ingestion.of(websocket)
    refusal: tuple[int, str] | None = None
    device_id = 0
    try:
        token = device_token_of(websocket)
        device_id = await run_in_threadpool(ingestion.writer.authenticate, token)
    except AuthenticationError as exc:
        refusal = (CLOSE_UNAUTHENTICATED, exc.message)
    except AppError as exc:  # the database is busy or unreachable
        refusal = (CLOSE_TRY_LATER, exc.message)
    await websocket.accept()
    if refusal is not None:
        await _close(websocket, *refusal)
        return
    await _Stream(websocket, ingestion, device_id=device_id).serve()
