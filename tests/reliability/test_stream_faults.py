"""The chunk stream under faults: a SIGKILLed server, lost acks, a server without the stream.

The device's own spool, uploader and stream uploader (device/streamer.py) against a real
``exotune serve``: every chunk is stored exactly once, with the very samples sent.
SQLite in the quick run, PostgreSQL too in the full one (as test_faults.py and
test_lost_ack.py).
"""

from __future__ import annotations

import asyncio
import random
import struct
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

from exotune.device import streamer
from exotune.device.spool import Spool
from exotune.device.streamer import StreamUploader
from exotune.device.uploader import Uploader
from exotune.server.settings import Settings

from ._faults_support import (
    Chunks,
    Provisioned,
    _free_port,
    assert_stored_once,
    full_run_only_on_postgresql,
    record_figures,
    running_clinic,
    wait_for,
)
from .conftest import budget


@dataclass
class StreamingDevice:
    """A device's spool and stream uploader (the real ones), running in a thread."""

    spool: Spool
    uploader: StreamUploader
    http: httpx.Client
    trial_id: int
    events: list[str]
    thread: threading.Thread | None = None

    @classmethod
    def open(cls, path: Path, base_url: str, device: Provisioned) -> StreamingDevice:
        """Waits capped at 50 ms (tests only)."""
        spool = Spool(path)
        http = httpx.Client(base_url=base_url, headers=device.auth, timeout=30)
        put = Uploader(http, spool, sleep=lambda s: time.sleep(min(s, 0.05)))
        events: list[str] = []
        uploader = StreamUploader(
            put, server_url=base_url, token=device.token, ack_timeout_s=5.0, on_event=events.append
        )
        return cls(spool, uploader, http, device.trial_id, events)

    def spool_chunk(self, chunks: Chunks, index: int) -> int:
        body, content_type, n = chunks.body(index)
        return int(self.spool.append(self.trial_id, body, content_type=content_type, n_samples=n))

    def start(self) -> None:
        self.thread = threading.Thread(target=self.uploader.run, daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.uploader.stop()
        if self.thread is not None:
            self.thread.join(timeout=30)
        self.http.close()
        self.spool.close()


@contextmanager
def streaming(devices: list[StreamingDevice]) -> Iterator[list[StreamingDevice]]:
    for device in devices:
        device.start()
    try:
        yield devices
    finally:
        for device in devices:
            device.close()


def acknowledged(devices: list[StreamingDevice]) -> int:
    return sum(d.uploader.stats.acknowledged for d in devices)


# ----- SIGKILL mid-stream --------------------------------------------------------------

KILLS = budget(1, 6)
DEVICES = 2
CHUNKS_PER_DEVICE = budget(40, 300)


@pytest.mark.serial
def test_sigkill_mid_stream_loses_and_doubles_nothing(settings: Settings, tmp_path: Path) -> None:
    full_run_only_on_postgresql(settings)
    chunks = Chunks.of(CHUNKS_PER_DEVICE)
    total = DEVICES * CHUNKS_PER_DEVICE
    rng = random.Random(21)
    with running_clinic(settings) as clinic:
        server = clinic.server
        provisioned = [clinic.provision(f"EW-WS-KILL-{k}", f"S-WS-1{k}") for k in range(DEVICES)]
        devices = [
            StreamingDevice.open(tmp_path / f"spool-{d.serial}.sqlite", server.url, d)
            for d in provisioned
        ]
        stop = threading.Event()

        def record(device: StreamingDevice) -> None:  # 0.1 s chunks, as the device makes them
            for index in range(CHUNKS_PER_DEVICE):
                if stop.is_set():
                    return
                device.spool_chunk(chunks, index)
                time.sleep(0.02)

        recorders = [threading.Thread(target=record, args=(d,), daemon=True) for d in devices]
        with streaming(devices):
            for thread in recorders:
                thread.start()
            try:
                for kill in range(1, KILLS + 1):
                    target = kill * total // (KILLS + 1)
                    wait_for(lambda t=target: acknowledged(devices) >= t, 180, f"{target} acked")
                    time.sleep(rng.uniform(0.0, 0.05))  # frames and acks in flight
                    server.kill()
                    server.start()  # same database, same port: the devices reconnect
                for thread in recorders:
                    thread.join(timeout=180)
                wait_for(lambda: acknowledged(devices) >= total, 180, "every chunk acked")
            finally:
                stop.set()
        for device, upload in zip(provisioned, devices, strict=True):
            stats = upload.uploader.stats
            assert stats.acknowledged == CHUNKS_PER_DEVICE, (stats, upload.events)
            assert stats.dead == 0
            assert upload.uploader.fallbacks == 0, upload.events  # it streamed throughout
            assert_stored_once(clinic, device.trial_id, chunks, CHUNKS_PER_DEVICE)
    assert sum(d.uploader.connections for d in devices) > DEVICES  # the kills cut sockets
    record_figures(
        "faults.sigkill_stream",
        backend=settings.effective_database_url.split(":")[0].split("+")[0],
        devices=DEVICES,
        chunks=total,
        sigkills=KILLS,
        sockets=sum(d.uploader.connections for d in devices),
        duplicates_acknowledged=sum(d.uploader.stats.duplicates for d in devices),
        lost=0,
        duplicated=0,
    )


# ----- acks lost: the socket is cut after the server committed -------------------------


class AckCutter:
    """A TCP proxy to ``upstream_port`` that, on its first ``cuts`` sockets, passes the
    upgrade and ``keep`` server frames, swallows the rest (the acks of chunks the server
    commits meanwhile) and cuts the socket after ``linger_s``: lost acknowledgements."""

    def __init__(self, upstream_port: int, *, cuts: int, keep: int, linger_s: float) -> None:
        self.upstream_port = upstream_port
        self.cuts, self.keep, self.linger_s = cuts, keep, linger_s
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.swallowed = 0
        self.sockets = 0
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)

    def __enter__(self) -> AckCutter:
        self._thread.start()
        start = asyncio.start_server(self._handle, "127.0.0.1", self.port)
        self._server = asyncio.run_coroutine_threadsafe(start, self._loop).result(30)
        return self

    def __exit__(self, *exc: object) -> None:
        self._loop.call_soon_threadsafe(self._server.close)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(30)

    async def _handle(self, client_r: asyncio.StreamReader, client_w: asyncio.StreamWriter) -> None:
        upstream_r, upstream_w = await asyncio.open_connection("127.0.0.1", self.upstream_port)
        self.sockets += 1
        cut = self.sockets <= self.cuts
        up = asyncio.ensure_future(_pipe(client_r, upstream_w))
        try:
            client_w.write(await upstream_r.readuntil(b"\r\n\r\n"))  # the 101 Switching Protocols
            frames = 0
            while True:
                frame = await _server_frame(upstream_r)
                frames += 1
                if cut and frames > self.keep:
                    self.swallowed += 1
                    if frames == self.keep + 1:
                        self._loop.call_later(self.linger_s, client_w.close)
                    continue
                client_w.write(frame)
                await client_w.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            up.cancel()
            client_w.close()
            upstream_w.close()


async def _pipe(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    try:
        while data := await reader.read(65536):
            writer.write(data)
            await writer.drain()
    except ConnectionError:
        pass
    finally:
        writer.close()


async def _server_frame(reader: asyncio.StreamReader) -> bytes:
    """One unmasked WebSocket frame, as a server sends it."""
    head = await reader.readexactly(2)
    length = head[1] & 0x7F
    extra = b""
    if length == 126:
        extra = await reader.readexactly(2)
        length = struct.unpack(">H", extra)[0]
    elif length == 127:
        extra = await reader.readexactly(8)
        length = struct.unpack(">Q", extra)[0]
    return head + extra + await reader.readexactly(length)


LOST_ACK_CHUNKS = 30


def test_lost_stream_acks_are_resent_and_stored_once(settings: Settings, tmp_path: Path) -> None:
    full_run_only_on_postgresql(settings)
    chunks = Chunks.of(LOST_ACK_CHUNKS)
    with running_clinic(settings) as clinic:
        device = clinic.provision("EW-WS-ACK-1", "S-WS-ACK-1")
        with AckCutter(clinic.server.port, cuts=2, keep=3, linger_s=0.5) as proxy:
            upload = StreamingDevice.open(tmp_path / "spool.sqlite", proxy.url, device)
            for index in range(LOST_ACK_CHUNKS):  # a backlog: a window of frames in flight
                upload.spool_chunk(chunks, index)
            with streaming([upload]):
                wait_for(lambda: acknowledged([upload]) >= LOST_ACK_CHUNKS, 120, "all acked")
            stats = upload.uploader.stats
        assert proxy.swallowed > 0
        assert stats.duplicates > 0, (stats, upload.events)  # re-sent after a lost ack: 200
        assert stats.created + stats.duplicates == stats.acknowledged == LOST_ACK_CHUNKS
        assert stats.dead == 0
        assert upload.uploader.fallbacks == 0, upload.events
        assert_stored_once(clinic, device.trial_id, chunks, LOST_ACK_CHUNKS)


# ----- a server without the stream -----------------------------------------------------


def test_without_the_stream_the_client_falls_back_to_put(
    settings: Settings, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    full_run_only_on_postgresql(settings)
    # A path the server has no socket for: its upgrade is refused (HTTP 403), as by a
    # server of before the stream or a proxy that does not pass WebSockets.
    monkeypatch.setattr(streamer, "STREAM_PATH", "/api/v1/device/no-such-stream")
    chunks = Chunks.of(10)
    with running_clinic(settings) as clinic:
        device = clinic.provision("EW-WS-PUT-1", "S-WS-PUT-1")
        upload = StreamingDevice.open(tmp_path / "spool.sqlite", clinic.server.url, device)
        for index in range(10):
            upload.spool_chunk(chunks, index)
        with streaming([upload]):
            wait_for(lambda: acknowledged([upload]) >= 10, 60, "all acked by PUT")
        assert upload.uploader.fallbacks == 1
        assert upload.uploader.connections == 0
        assert any("refused the chunk stream (403)" in e for e in upload.events), upload.events
        assert upload.uploader.stats.created == 10
        assert_stored_once(clinic, device.trial_id, chunks, 10)
