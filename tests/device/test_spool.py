"""The spool on a real SQLite file, and the uploader's answers to each status over real HTTP."""

from __future__ import annotations

import json
import random
import subprocess
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import httpx
import pytest

from exotune.device.chunks import CONTENT_TYPE, decode_exo1_header, encode_exo1
from exotune.device.spool import Spool
from exotune.device.uploader import BACKOFF_MAX_S, Outcome, Uploader, backoff_s


def _body(t0: float, n: int = 3) -> bytes:
    return encode_exo1(
        t0_s=t0, sample_rate_hz=100.0, thigh_angle_deg=[1.0] * n, grf=[2.0] * n, fsm_codes=[0] * n
    )


def test_seqs_order_acknowledgement_and_dead_letters(tmp_path: Path) -> None:
    with Spool(tmp_path / "spool.sqlite") as spool:
        assert spool.pragmas() == {"journal_mode": "wal", "synchronous": 2}
        seqs = [spool.append(t, _body(i), content_type=CONTENT_TYPE, n_samples=3)
                for i, t in enumerate([7, 7, 8, 7])]  # fmt: skip
        assert seqs == [0, 1, 0, 2]  # numbered per trial
        first = spool.oldest()
        assert first is not None
        assert (first.trial_id, first.seq) == (7, 0)
        assert decode_exo1_header(first.body)[:2] == (3, 0.0)
        spool.record_failure(first.id, "ConnectError")
        spool.acknowledge(first.id)
        second = spool.oldest()
        assert second is not None
        assert (second.trial_id, second.seq) == (7, 1)
        spool.dead_letter(second, status=409, detail="Chunk 1 of trial 7 is already stored")
        assert spool.pending_seqs(7) == [2]
        assert spool.pending_count() == 2
        (dead,) = spool.dead_letters()
        assert (dead.trial_id, dead.seq, dead.status) == (7, 1, 409)
        assert dead.detail == "Chunk 1 of trial 7 is already stored"
        assert dead.body == second.body  # kept whole, never silently dropped
        assert spool.dead_letter_count() == 1


def test_survives_a_process_that_dies_without_closing(tmp_path: Path) -> None:
    path = tmp_path / "spool.sqlite"
    script = (
        "import os, sys\n"
        "from exotune.device.spool import Spool\n"
        "s = Spool(sys.argv[1])\n"
        "for i in range(5):\n"
        "    s.append(3, bytes([i]) * 10, content_type='x', n_samples=1)\n"
        "os._exit(0)\n"  # no close, no atexit
    )
    done = subprocess.run([sys.executable, "-c", script, str(path)], timeout=60)
    assert done.returncode == 0
    with Spool(path) as spool:
        assert spool.pending_seqs(3) == [0, 1, 2, 3, 4]
        for i in range(5):
            chunk = spool.oldest()
            assert chunk is not None
            assert chunk.body == bytes([i]) * 10  # oldest first
            spool.acknowledge(chunk.id)
        assert spool.pending_count() == 0
    with Spool(path) as spool:  # the numbering survives the acknowledged chunks
        assert spool.append(3, b"x", content_type="x", n_samples=1) == 5


# ----- the uploader against a scripted HTTP server -------------------------------------


class _Script:
    """Answers to give, in order, and the requests received."""

    def __init__(self, answers: list[tuple[int, dict[str, str], object]]) -> None:
        self.answers = answers
        self.requests: list[tuple[str, bytes, str]] = []


@contextmanager
def _server(script: _Script) -> Iterator[str]:
    class Handler(BaseHTTPRequestHandler):
        def do_PUT(self) -> None:
            body = self.rfile.read(int(self.headers["Content-Length"]))
            script.requests.append((self.path, body, self.headers["Content-Type"]))
            status, headers, payload = script.answers.pop(0)
            data = json.dumps(payload).encode()
            self.send_response(status)
            for name, value in headers.items():
                self.send_header(name, value)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

        def log_message(self, *args: object) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def _uploader(url: str, spool: Spool, waits: list[float]) -> Uploader:
    return Uploader(
        httpx.Client(base_url=url, timeout=5),
        spool,
        rng=random.Random(1),
        sleep=waits.append,
    )


def test_each_answer_is_handled_as_the_contract_says(tmp_path: Path) -> None:
    detail = {"detail": "Chunk 1 of trial 4 is already stored with different samples."}
    script = _Script(
        [
            (429, {"Retry-After": "2"}, {"detail": "too fast"}),
            (201, {}, {}),
            (503, {"Retry-After": "1"}, {"detail": "busy"}),
            (500, {}, {"detail": "boom"}),
            (500, {}, {"detail": "boom"}),
            (200, {}, {}),  # a re-send the server had stored already
            (409, {}, detail),
            (422, {}, {"detail": "'grf' has 1 samples"}),
        ]
    )
    with Spool(tmp_path / "spool.sqlite") as spool, _server(script) as url:
        for i in range(4):
            spool.append(4, _body(float(i)), content_type=CONTENT_TYPE, n_samples=3)
        waits: list[float] = []
        uploader = _uploader(url, spool, waits)
        outcomes = []
        while (attempt := uploader.run_once()) is not None:
            outcomes.append((attempt.outcome, attempt.status, attempt.chunk.seq))
        assert outcomes == [
            (Outcome.RETRY_AFTER, 429, 0),
            (Outcome.ACKNOWLEDGED, 201, 0),
            (Outcome.RETRY_AFTER, 503, 1),
            (Outcome.BACKOFF, 500, 1),
            (Outcome.BACKOFF, 500, 1),
            (Outcome.ACKNOWLEDGED, 200, 1),
            (Outcome.DEAD, 409, 2),
            (Outcome.DEAD, 422, 3),
        ]
        # Retry-After plus at most 20 % jitter; then 0.5 s doubling, with jitter
        assert 2.0 <= waits[0] <= 2.4
        assert 1.0 <= waits[1] <= 1.2
        assert 0.25 <= waits[2] <= 0.5
        assert 0.5 <= waits[3] <= 1.0
        assert len(waits) == 4
        assert [path for path, _, _ in script.requests[:2]] == [
            "/api/v1/device/trials/4/chunks/0"
        ] * 2
        assert all(ct == CONTENT_TYPE for _, _, ct in script.requests)
        assert script.requests[0][1] == script.requests[1][1]  # re-sent unchanged
        dead = spool.dead_letters()
        assert [(d.seq, d.status) for d in dead] == [(2, 409), (3, 422)]
        assert dead[0].detail == detail["detail"]
        assert spool.pending_count() == 0
        assert (uploader.stats.created, uploader.stats.duplicates, uploader.stats.dead) == (1, 1, 2)


def test_network_errors_back_off_and_keep_the_chunk(tmp_path: Path) -> None:
    with Spool(tmp_path / "spool.sqlite") as spool:
        spool.append(1, _body(0.0), content_type=CONTENT_TYPE, n_samples=3)
        waits: list[float] = []
        uploader = _uploader("http://127.0.0.1:9", spool, waits)  # nothing listens there
        for _ in range(3):
            attempt = uploader.run_once()
            assert attempt is not None
            assert attempt.outcome is Outcome.BACKOFF
            assert attempt.status is None
        assert spool.pending_count() == 1
        chunk = spool.oldest()
        assert chunk is not None
        assert chunk.attempts == 3
        assert waits[0] <= waits[1] * 2 + 1e-9
        assert 1.0 <= waits[2] <= 2.0


@pytest.mark.parametrize("failures", [1, 2, 3, 6, 7, 20])
def test_backoff_doubles_from_half_a_second_to_thirty(failures: int) -> None:
    ceiling = min(BACKOFF_MAX_S, 0.5 * 2 ** (failures - 1))
    for seed in range(20):
        assert ceiling / 2 <= backoff_s(failures, random.Random(seed)) <= ceiling


def test_a_refusal_that_is_not_the_servers_is_retried_not_dead_lettered(tmp_path: Path) -> None:
    # A proxy or a wrong base URL answers 404/403 without exotune's {"detail": ...}.
    script = _Script([(404, {}, "<html>Not Found</html>"), (201, {}, {})])
    with Spool(tmp_path / "spool.sqlite") as spool, _server(script) as url:
        spool.append(4, _body(1.0), content_type=CONTENT_TYPE, n_samples=3)
        uploader = _uploader(url, spool, [])
        first, second = uploader.run_once(), uploader.run_once()
        assert first is not None
        assert second is not None
        assert (first.outcome, first.status) == (Outcome.BACKOFF, 404)
        assert (second.outcome, second.status) == (Outcome.ACKNOWLEDGED, 201)
        assert spool.dead_letters() == []
